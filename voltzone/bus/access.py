"""Zenoh access control of a deployment: what each identity may publish and subscribe to.

A router (``voltzone router``) enforces it on every link, by the common name of the certificate
the link was opened with (mutual TLS, :mod:`voltzone.bus.pki`); anything not allowed is denied:

* ``zoneN`` publishes on ``voltzone/*/zone/N/**`` and its own liveliness token only, and receives
  the steps, the boundary messages and heartbeats (not the other zones' decisions);
* ``orchestrator`` publishes the steps and the step records, and receives everything the zones send;
* ``observer...`` receives everything and publishes nothing;
* ``router...`` (the routers of other sites) pass everything.

Key expressions match every run (``voltzone/*/...``): the rules follow the identities, not a run.
A publisher must learn of the subscribers whose patterns meet its keys (a client stops sending
where it knows of none), so every sender receives the subscriber declarations, which reveal
patterns only.
"""

from __future__ import annotations

from voltzone.bus.pki import sender_of

_LIVE = ["declare_liveliness_subscriber", "liveliness_query"]
_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        *_LIVE]
_ZONE_INPUT = ["voltzone/*/step", "voltzone/*/zone/*/boundary", "voltzone/*/zone/*/heartbeat"]
ALIVE = "voltzone/*/alive/**"


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def _zone_rules(name: str, z: int) -> list[dict]:
    own = f"voltzone/*/zone/{z}/**"
    return [_rule(f"{name}-publish", "ingress", ["put"], [own]),
            _rule(f"{name}-token", "ingress", ["liveliness_token"], [f"voltzone/*/alive/{name}"]),
            _rule(f"{name}-subscribe", "ingress", ["declare_subscriber"], _ZONE_INPUT),
            _rule(f"{name}-watch", "ingress", _LIVE, [ALIVE]),
            _rule(f"{name}-receive", "egress", ["put"], _ZONE_INPUT),
            _rule(f"{name}-matching", "egress", ["declare_subscriber"], ["voltzone/**"]),
            _rule(f"{name}-alive", "egress", ["liveliness_token", "reply"], [ALIVE])]


def _orchestrator_rules(name: str) -> list[dict]:
    zones = "voltzone/*/zone/**"
    return [_rule(f"{name}-publish", "ingress", ["put"], ["voltzone/*/step", "voltzone/*/record"]),
            _rule(f"{name}-token", "ingress", ["liveliness_token"], [f"voltzone/*/alive/{name}"]),
            _rule(f"{name}-subscribe", "ingress", ["declare_subscriber"], [zones]),
            _rule(f"{name}-watch", "ingress", _LIVE, [ALIVE]),
            _rule(f"{name}-receive", "egress", ["put"], [zones]),
            _rule(f"{name}-matching", "egress", ["declare_subscriber"], ["voltzone/**"]),
            _rule(f"{name}-alive", "egress", ["liveliness_token", "reply"], [ALIVE])]


def _observer_rules(name: str) -> list[dict]:
    return [_rule(f"{name}-subscribe", "ingress", ["declare_subscriber", *_LIVE], ["voltzone/**"]),
            _rule(f"{name}-receive", "egress", ["put", "liveliness_token", "reply"], ["voltzone/**"])]


def _router_rules(name: str) -> list[dict]:
    return [_rule(f"{name}-in", "ingress", _ALL, ["voltzone/**"]),
            _rule(f"{name}-out", "egress", _ALL, ["voltzone/**"])]


def rules_of(name: str) -> list[dict]:
    """The allow rules of one identity (none for a name that is no identity)."""
    sender = sender_of(name)
    if sender is not None:
        return _orchestrator_rules(name) if sender < 0 else _zone_rules(name, sender)
    if name.startswith("observer"):
        return _observer_rules(name)
    if name.startswith("router"):
        return _router_rules(name)
    return []


def access_control(names: list[str]) -> dict:
    """Zenoh's ``access_control`` section for the identities ``names`` (default: deny)."""
    rules, subjects, policies = [], [], []
    for name in names:
        own = rules_of(name)
        if not own:
            continue
        rules += own
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


__all__ = ["access_control", "rules_of"]
