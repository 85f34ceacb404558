"""System tier: a real Prometheus scrapes the agent of the demo robot.

The demo (``candiag demo --faults none --keep-running --metrics``) runs in
its private network and PID namespaces as in tests/test_system_agent.py;
Prometheus (Debian's package, which tools/run-tests installs) runs in the
same network namespace (``nsenter --net``) on a loopback port, with a
config written here, scraping the agent every 200 ms. The test silences the
drive (``candiag inject``) and asks Prometheus' HTTP API, from inside that
namespace too, what it saw: the drive's heartbeat age rising, the drive
abnormal, its repair counted.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import urllib.parse

import pytest

from tests.test_metrics import dashboard_queries
from tests.test_system_agent import ROOT, RunningDemo, needs_netns, wait_until

pytestmark = pytest.mark.system

PROMETHEUS = shutil.which("prometheus")
needs_prometheus = pytest.mark.skipif(
    PROMETHEUS is None, reason="no prometheus (Debian's package; make test installs it)")

#: inside the demo's own network namespace: nothing else listens there
METRICS_PORT, PROMETHEUS_PORT = 9464, 9090
#: the drive is abnormal from its diagnosis until it recovered, some 200 ms in
#: the demo (silence-drive: diagnosed 869-879 ms after the fault, recovered
#: 1071-1072): scrapes every 100 ms see it at least once
SCRAPE = "100ms"
CONFIG = f"""
global:
  scrape_interval: {SCRAPE}
  scrape_timeout: {SCRAPE}
scrape_configs:
  - job_name: candiag
    static_configs:
      - targets: ["127.0.0.1:{METRICS_PORT}"]
"""
#: a fetch from inside the namespace (the test's own process is outside it)
FETCH = "import sys, urllib.request; sys.stdout.write(urllib.request.urlopen(sys.argv[1], timeout=10).read().decode())"


class Prometheus:
    def __init__(self, demo: RunningDemo) -> None:
        self.demo = demo
        self.dir = demo.tmpdir / "prometheus"
        (self.dir / "data").mkdir(parents=True)
        (self.dir / "prometheus.yml").write_text(CONFIG)
        self.log = open(self.dir / "prometheus.log", "w")
        # --net only: nsenter execs prometheus, a child of this test that it can stop
        self.proc = subprocess.Popen(
            ["nsenter", "--target", str(demo.init_pid()), "--net", "--", PROMETHEUS,
             f"--config.file={self.dir / 'prometheus.yml'}",
             f"--storage.tsdb.path={self.dir / 'data'}",
             f"--web.listen-address=127.0.0.1:{PROMETHEUS_PORT}"],
            stdout=self.log, stderr=subprocess.STDOUT)

    def api(self, path: str, **params: str) -> dict:
        url = f"http://127.0.0.1:{PROMETHEUS_PORT}/api/v1/{path}?{urllib.parse.urlencode(params)}"
        proc = subprocess.run(["nsenter", "--target", str(self.demo.init_pid()), "--net", "--",
                               sys.executable, "-c", FETCH, url],
                              capture_output=True, text=True, timeout=30)
        if proc.returncode != 0:
            return {"status": "unreachable", "error": proc.stderr.strip().splitlines()[-1:]}
        return json.loads(proc.stdout)

    def query(self, promql: str) -> list[dict]:
        answer = self.api("query", query=promql)
        return answer["data"]["result"] if answer.get("status") == "success" else []

    def scalar(self, promql: str, wait_s: float = 3.0) -> float | None:
        """The one value of ``promql``; None if there is none for ``wait_s``
        (a scrape that failed under load marks every series stale until the
        next one)."""
        result = wait_until(lambda: self.query(promql), wait_s, 0.2)
        return float(result[0]["value"][1]) if result and len(result) == 1 else None

    def close(self) -> str:
        if self.log.closed:
            return ""
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        return (self.dir / "prometheus.log").read_text(errors="replace")[-3000:]


@needs_netns
@needs_prometheus
def test_prometheus_sees_a_silent_drive_its_diagnosis_and_its_repair():
    demo = RunningDemo("--metrics", f"127.0.0.1:{METRICS_PORT}")
    prometheus = None
    try:
        demo.wait_up()
        prometheus = Prometheus(demo)
        up = wait_until(lambda: prometheus.scalar('up{job="candiag"}') == 1
                        and prometheus.scalar("candiag_healthy") == 1, 60, 0.5)
        assert up, f"Prometheus never scraped a healthy agent:\n{prometheus.close()}"
        assert prometheus.scalar('candiag_component_abnormal{component="drive"}') == 0
        assert prometheus.scalar('candiag_repairs_total{component="drive",result="ok"}') == 0
        before = prometheus.scalar('candiag_canopen_heartbeat_age_seconds{node="drive"}')
        assert before is not None and before < 0.3  # a heartbeat every 100 ms

        # the demo's agent, found without options (no agent on the default socket)
        env = {k: v for k, v in demo.env.items() if k != "CANDIAG_SOCKET"}
        env["XDG_RUNTIME_DIR"] = str(demo.tmpdir / "run")  # nothing there
        for args in (["--openmetrics"], ["--json"]):
            status = subprocess.run([sys.executable, "-m", "candiag", "status", *args], cwd=ROOT,
                                    env=env, capture_output=True, text=True, timeout=30)
            assert status.returncode == 0, status.stderr
        assert "candiag_healthy 1.0" in subprocess.run(
            [sys.executable, "-m", "candiag", "status", "--openmetrics"], cwd=ROOT, env=env,
            capture_output=True, text=True, timeout=30).stdout

        inject = subprocess.run([sys.executable, "-m", "candiag", "inject", "silence-drive"],
                                cwd=ROOT, env=demo.env, capture_output=True, text=True, timeout=30)
        assert inject.returncode == 0, inject.stderr
        repaired = wait_until(lambda: prometheus.scalar(
            'candiag_repairs_total{component="drive",result="ok"}') == 1, 60, 0.5)
        assert repaired, json.dumps(prometheus.query('candiag_repairs_total{component="drive"}'))
        time.sleep(1.0)  # a few scrapes after the repair

        # the raw samples of the last 60 s, as Prometheus stored them
        ages = [float(v) for _t, v in prometheus.query(
            'candiag_canopen_heartbeat_age_seconds{node="drive"}[60s]')[0]["values"]]
        top = ages.index(max(ages))
        assert max(ages) > 0.3, ages  # past the consumer time (3 x 100 ms)
        rising = ages[max(0, top - 3):top + 1]
        assert len(rising) >= 2 and rising == sorted(rising) and rising[0] < rising[-1], ages
        assert ages[-1] < 0.3, ages  # heartbeats again after the repair
        assert prometheus.scalar(
            'max_over_time(candiag_component_abnormal{component="drive",kind="canopen_node"}[60s])') == 1
        assert prometheus.scalar('candiag_component_abnormal{component="drive"}') == 0  # recovered
        assert prometheus.scalar(
            'max_over_time(candiag_component_abnormal{component="sonar"}[60s])') == 0
        assert prometheus.scalar("candiag_diagnoses_total") >= 1
        assert prometheus.scalar('candiag_repairs_total{component="drive",result="failed"}') == 0

        # every query of the Grafana dashboard runs and, but for the lists of
        # what is wrong now (nothing, after the repair), finds series
        # (a scrape that failed under load marks every series stale until the
        # next one: an empty answer is asked again, for a few seconds)
        empty = []
        for expr in dashboard_queries():
            if expr.startswith("label_values("):  # Grafana's, not PromQL
                continue
            promql = expr.replace("$instance", ".*").replace("$__rate_interval", "5s")
            answers = []

            def found() -> bool:
                answers.append(prometheus.api("query", query=promql))
                return answers[-1].get("status") == "success" and bool(answers[-1]["data"]["result"])

            nothing_wrong = "== 1" in promql and ("abnormal" in promql or "violated" in promql)
            if not wait_until(found, 0 if nothing_wrong else 5, 0.2):
                assert answers[-1].get("status") == "success", (promql, answers[-1])
                empty.append(promql)
        assert all("== 1" in e and ("abnormal" in e or "violated" in e) for e in empty), \
            (empty, prometheus.query("up"))
    finally:
        log = prometheus.close() if prometheus is not None else ""
        left = demo.close()
    assert left == [], f"the demo left processes behind: {left}\n{log}"
