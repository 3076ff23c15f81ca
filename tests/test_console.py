"""The operator console in a real browser: headless Chromium from the system packages, driven by
selenium (no browser download).  Skipped, saying what is missing, where Chromium or its driver is
not installed (``make test`` installs them where it can).  Screenshots go to the test's folder."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from voltzone.bus.transport import free_loopback_port
from voltzone.orchestrator.cli import main

MISSING = [name for name in ("chromium", "chromedriver") if shutil.which(name) is None]
try:
    from selenium import webdriver
    from selenium.webdriver.common.by import By
except ImportError:
    MISSING.append("the selenium package")
pytestmark = pytest.mark.skipif(bool(MISSING), reason=f"the console's browser tests need {', '.join(MISSING)}")
CLI = [sys.executable, "-m", "voltzone.orchestrator.cli"]


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on {port}")


def _console(*args: str) -> tuple[subprocess.Popen, str]:
    port = free_loopback_port()
    proc = subprocess.Popen([*CLI, "console", *args, "--port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    _wait_port(port, proc)
    return proc, f"http://127.0.0.1:{port}/"


def _browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1400,900"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = webdriver.ChromeService(executable_path=shutil.which("chromedriver"))
    return webdriver.Chrome(options=opts, service=service)


def _ready(driver, timeout_s: float = 30) -> float:
    """Seconds until the page has drawn the grid and the steps."""
    t = time.monotonic()
    while driver.execute_script("return document.body.dataset.ready") != "yes":
        assert time.monotonic() - t < timeout_s, "the page never became ready"
        time.sleep(0.02)
    return time.monotonic() - t


def _open(driver, url: str) -> int:
    """Load the page and wait until it is ready; the buses it draws."""
    driver.get(url)
    _ready(driver)
    return len(driver.find_elements(By.CSS_SELECTOR, "circle.bus"))


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def rule_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("console") / "run"
    assert main(["run", "--controller", "rule", "--steps", "2", "--quiet", "--out", str(out)]) == 0
    return out


def test_the_page_shows_the_grid_and_a_switchings_reason_without_console_errors(rule_run, tmp_path) -> None:
    proc, url = _console("--run", str(rule_run))
    driver = _browser()
    try:
        assert _open(driver, url) == 16
        assert len(driver.find_elements(By.CSS_SELECTOR, "#timeline li")) == 2
        assert _agents(driver) == {} and "no zone agents" in driver.find_element(By.ID, "agents-note").text
        move = next(m for m in driver.find_elements(By.CSS_SELECTOR, "#moves li.move")
                    if m.text.startswith("bank at bus 1:"))
        move.click()
        reason = driver.find_element(By.ID, "reason").text
        assert "keeps in the band: bus 1 (" in reason and "saves" in reason and "next best" in reason
        driver.save_screenshot(str(tmp_path / "console-run.png"))
        assert (tmp_path / "console-run.png").stat().st_size > 10_000
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
        csv_text = driver.execute_script("return fetch('/steps.csv').then(r => r.text())")
        assert csv_text.splitlines()[0].startswith("run,step,status") and len(csv_text.splitlines()) == 3
    finally:
        driver.quit()
        _stop(proc)


def _agents(driver) -> dict[str, list[str]]:
    """The agents' panel: zone -> its cells."""
    return driver.execute_script(  # in one go: the live panel is redrawn twice a second
        "return Object.fromEntries([...document.querySelectorAll('#agents tbody tr')].map(r => "
        "[r.id.replace('agent-', ''), [...r.cells].slice(1).map(c => c.textContent)]))")


def test_a_step_a_running_supervise_logs_or_publishes_appears_within_2_s(tmp_path) -> None:
    """Two consoles follow one supervised run with identities: one tails its decision log, one reads its
    bus as an observer.  Each step shows on both pages within 2 s of being logged; the bus page shows
    every agent alive and heard from while the run goes, and the run's end."""
    from voltzone.bus import pki

    pki.init(tmp_path / "pki")
    pki.issue(tmp_path / "pki", ["orchestrator", "zone0", "zone1", "zone2", "observer"])
    log, endpoint = tmp_path / "decisions.jsonl", f"tls/127.0.0.1:{free_loopback_port()}"
    consoles = [_console("--live", str(log)),  # before the log exists: the console waits for it
                _console("--live", endpoint, "--pki", str(tmp_path / "pki"), "--identity", "observer")]
    drivers, sup = [], None
    try:
        for _, url in consoles:
            drivers.append(_browser())
            drivers[-1].get(url)
            _ready(drivers[-1])
        sup = subprocess.Popen([*CLI, "supervise", "--steps", "4", "--deadline", "30", "--heartbeat", "0.25",
                                "--heartbeat-timeout", "2", "--quiet", "--log", str(log), "--pki",
                                str(tmp_path / "pki"), "--listen", endpoint],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lags, health = [], []
        rows = [lambda d=d: len(d.find_elements(By.CSS_SELECTOR, "#timeline li")) for d in drivers]
        while True:  # every step logged after the pages loaded is timed until it shows on both
            ended = sup.poll() is not None
            logged = log.read_bytes().count(b"\n") - 1 if log.exists() else 0
            if logged > min(r() for r in rows):
                t = time.monotonic()
                while min(r() for r in rows) < logged:
                    assert time.monotonic() - t < 2.0, "a logged step did not appear within 2 s"
                    time.sleep(0.02)
                lags.append(time.monotonic() - t)
                health.append(_agents(drivers[1]))
            elif ended:
                break
            time.sleep(0.02)
        assert sup.wait(timeout=120) == 0, sup.stderr.read()
        assert [r() for r in rows] == [4, 4] and len(lags) >= 1 and max(lags) < 2.0, lags
        assert all(sorted(h) == ["0", "1", "2"] for h in health), health
        assert len(health) >= 2, health
        for h in health[:-1]:  # heard while the run went (the agents leave after the last step): alive, and
            # a heartbeat younger than its timeout
            assert all(cells[0] == "yes" and float(cells[1].split()[0]) < 2.0 for cells in h.values()), h
        t = time.monotonic()  # the orchestrator's stop, and the agents' liveliness gone
        while "the run has ended" not in drivers[1].find_element(By.ID, "agents-note").text or any(
                cells[0] == "yes" for cells in _agents(drivers[1]).values()):
            assert time.monotonic() - t < 10.0, _agents(drivers[1])
            time.sleep(0.1)
        for d, name in zip(drivers, ("log", "bus"), strict=True):
            d.save_screenshot(str(tmp_path / f"console-live-{name}.png"))
            assert [e for e in d.get_log("browser") if e["level"] == "SEVERE"] == []
        print(f"steps shown after logging (s): {[round(x, 3) for x in lags]}")
    finally:
        for d in drivers:
            d.quit()
        for p in [c for c, _ in consoles] + [sup]:
            if p is not None:
                _stop(p)


def test_a_zenoh_compare_folder_shows_each_agents_health_at_each_step(tmp_path) -> None:
    out = tmp_path / "cmp"
    assert main(["compare", "--transport", "zenoh", "--methods", "exchange", "--steps", "1", "--quiet",
                 "--out", str(out)]) == 0
    proc, url = _console("--run", str(out))
    driver = _browser()
    try:
        assert _open(driver, url) == 16
        assert [o.text for o in driver.find_elements(By.CSS_SELECTOR, "#run option")] == ["exchange"]
        agents = _agents(driver)  # every zone alive as the step ended, its rounds and why it stopped
        assert sorted(agents) == ["0", "1", "2"] and all(c[0] == "yes" and c[3].isdigit() for c in agents.values())
        assert all(c[5] for c in agents.values()), agents
        assert driver.find_element(By.ID, "agents-note").text == "at the end of step 1"
        move = driver.find_elements(By.CSS_SELECTOR, "#moves li.move")[0]
        move.click()
        assert "saves" in driver.find_element(By.ID, "reason").text
        driver.save_screenshot(str(tmp_path / "console-zenoh-run.png"))
        assert [e for e in driver.get_log("browser") if e["level"] == "SEVERE"] == []
    finally:
        driver.quit()
        _stop(proc)


def test_bad_console_input_is_one_line_and_exit_code_2(rule_run, tmp_path, capsys) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for argv, said in ((["--run", str(tmp_path)], "not a voltzone run folder"),
                           (["--live", str(rule_run / "summary.json")], "not a voltzone decision log"),
                           ([], "give exactly one of"),
                           (["--run", str(rule_run), "--port", str(port)], f"cannot listen on 127.0.0.1:{port}"),
                           (["--live", "tcp/nohost"], "not a Zenoh endpoint"),
                           (["--live", "tls/127.0.0.1:7447"], "a tls/ endpoint needs --pki"),
                           (["--live", "tls/127.0.0.1:7447", "--pki", str(tmp_path)], "certificate='ca.pem': missing"),
                           (["--live", "tcp/127.0.0.1:7447", "--run-id", "a.b"], "letters, digits")):
            assert main(["console", *argv]) == 2, argv
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and said in err[0], err


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_case1354pegase_is_interactive_within_1_s(tmp_path) -> None:
    """relax-round's first step of case1354pegase: the page ready, and a switching's reason shown,
    each within 1 s (printed)."""
    pytest.importorskip("pandapower", reason="case1354pegase comes from pandapower")
    out = tmp_path / "r1354"
    assert main(["run", "--case", "case1354pegase", "--controller", "relax-round", "--steps", "1", "--free-q",
                 "--stability-limit", "off", "--quiet", "--out", str(out)]) == 0
    proc, url = _console("--run", str(out))
    driver = _browser()
    try:
        t = time.monotonic()
        driver.get(url)
        _ready(driver)
        ready = time.monotonic() - t
        assert len(driver.find_elements(By.CSS_SELECTOR, "circle.bus")) == 1354
        move = driver.find_elements(By.CSS_SELECTOR, "#moves li.move")[0]
        t = time.monotonic()
        move.click()
        while "saves" not in driver.find_element(By.ID, "reason").text:
            assert time.monotonic() - t < 1.0, "no reason within 1 s of the click"
            time.sleep(0.005)
        click = time.monotonic() - t
        driver.save_screenshot(str(tmp_path / "console-1354.png"))
        print(f"case1354pegase: page ready {ready:.2f} s after navigation, reason {click * 1e3:.0f} ms after a click")
        assert ready < 1.0 and [e for e in driver.get_log("browser") if e["level"] == "SEVERE"] == []
    finally:
        driver.quit()
        _stop(proc)


@pytest.mark.slow
def test_a_studys_cases_are_browsed_one_run_each(tmp_path) -> None:
    out = tmp_path / "study"
    assert main(["study", "--cases", "2", "--steps", "2", "--models", "rule,none", "--jobs", "1", "--quiet",
                 "--out", str(out)]) == 0
    proc, url = _console("--study", str(out))
    driver = _browser()
    try:
        driver.get(url)
        _ready(driver)
        names = [o.text for o in driver.find_elements(By.CSS_SELECTOR, "#run option")]
        assert sorted(names) == ["none case 0", "none case 1", "rule case 0", "rule case 1"]
        assert len(driver.find_elements(By.CSS_SELECTOR, "#timeline li")) == 2
        assert [e for e in driver.get_log("browser") if e["level"] == "SEVERE"] == []
    finally:
        driver.quit()
        _stop(proc)
