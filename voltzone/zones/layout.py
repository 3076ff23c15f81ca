"""Drawing positions of the built-in case's buses (approximate geography: longitude, latitude).

For figures only; the electrical model never reads them.
"""

from __future__ import annotations

SOUTH_NORWAY16 = {
    1: (8.0, 58.15),  # Vest Agder
    2: (8.8, 58.45),  # Aust Agder
    3: (10.2, 59.25),  # Vestfold
    4: (11.1, 59.3),  # Østfold
    5: (10.75, 59.9),  # Oslo
    6: (10.2, 59.75),  # Drammen
    7: (10.0, 60.8),  # Oppland
    8: (9.5, 61.6),  # Oppland North
    9: (6.6, 60.3),  # Hardanger
    10: (7.1, 61.2),  # Sogn og Fjordane
    11: (5.85, 61.45),  # Sogn og Fjordane (G)
    12: (5.3, 60.4),  # Bergen
    13: (5.5, 59.8),  # Hordaland South
    14: (5.6, 59.4),  # Rogaland North
    15: (5.75, 58.95),  # Stavanger
    16: (6.0, 58.45),  # Rogaland South
}

LAYOUTS = {"south_norway16": SOUTH_NORWAY16}
