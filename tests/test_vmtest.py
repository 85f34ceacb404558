"""tools/vmtest: the VM tier's time scale is measured (calibrate.py) and reaches
pytest in the guest through the job script run.py writes.

The job script is run here on the host, as the guest's chroot runs it: the
plumbing (host figures, the guest's measurement, the scale sourced into
pytest's environment) is the same; only the speed differs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools" / "vmtest"))

import calibrate  # noqa: E402
import run as vmrun  # noqa: E402

PARTS = ("startup", "frames", "cpu")


def test_the_scale_is_margin_times_the_factor_rounded_up_with_a_floor() -> None:
    assert calibrate.scale_of(10.0, margin=1.5, floor=3.0) == 15.0
    assert calibrate.scale_of(10.01, margin=1.5, floor=3.0) == 15.1  # up, never down
    assert calibrate.scale_of(1.2, margin=1.5, floor=3.0) == 3.0  # the floor
    assert calibrate.scale_of(40.0, margin=1.0, floor=3.0) == 40.0


def test_the_factor_weighs_the_parts_by_their_time() -> None:
    host = {"startup": 0.1, "frames": 0.01, "cpu": 0.09}
    guest = {"startup": 4.0, "frames": 1.0, "cpu": 3.0}
    assert calibrate.factor_of(guest, host) == pytest.approx(8.0 / 0.2)
    # a part the host does in no time cannot blow the factor up on its own
    assert calibrate.factor_of({**guest, "frames": 100.0}, {**host, "frames": 0.0}) == \
        pytest.approx(107.0 / 0.19)


def test_measure_times_every_part_of_the_workload() -> None:
    out = subprocess.run([sys.executable, str(ROOT / "tools/vmtest/calibrate.py"), "measure",
                          "--parallel", "2"], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    result = json.loads(out)
    assert all(result[p] > 0 for p in PARTS), result
    assert result["parallel"] == 2
    assert result["interface"] in ("socketcan", "virtual")


def _job(tmp_path: Path, **kw) -> Path:
    results = tmp_path / "results"
    results.mkdir()
    vmrun.write_job(results, sys.executable, ["--co", "tests/socketcan/test_socketcan_robot.py"],
                    extra_env=[], vcan=["vcan0"], hostroot_cache="cache=loose", **kw)
    return results


def test_the_job_measures_the_guest_and_gives_pytest_the_scale(tmp_path: Path) -> None:
    results = _job(tmp_path, time_scale=None, margin=2.0, floor=1.0)
    host = vmrun.measure_host(sys.executable, results / "host.json")
    assert host is not None and all(host[p] > 0 for p in PARTS)
    # the guest's figures are compared with ones 4x faster than this machine:
    # the factor found is then about 4, whatever this machine's speed
    fast = {**host, **{p: host[p] / 4 for p in PARTS}}
    (results / "host.json").write_text(json.dumps(fast))
    done = subprocess.run(["sh", str(results / "job.sh")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    env = dict(line.split("=", 1) for line in (results / "scale.env").read_text().split())
    factor, scale = float(env["CANDIAG_GUEST_FACTOR"]), float(env["CANDIAG_TIME_SCALE"])
    assert 1.5 < factor < 40, factor  # 4 on a quiet machine; loaded, more
    assert scale == calibrate.scale_of(factor, margin=2.0, floor=1.0)
    # the tier's first lines: the measurement, then pytest's header with the same scale
    first = done.stdout.splitlines()[0]
    assert first.startswith("vmtest: guest measured ") and f"CANDIAG_TIME_SCALE={scale:g}" in first
    assert f"CANDIAG_TIME_SCALE={scale:g} (guest measured {factor:g}x slower)" in done.stdout


def test_a_given_time_scale_is_used_as_it_is(tmp_path: Path) -> None:
    results = _job(tmp_path, time_scale=7.0)
    job = (results / "job.sh").read_text()
    assert "calibrate.py" not in job and "CANDIAG_TIME_SCALE=7 " in job
    done = subprocess.run(["sh", str(results / "job.sh")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "CANDIAG_TIME_SCALE=7" in done.stdout and "guest measured" not in done.stdout
