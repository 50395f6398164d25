"""``python -m compare.run.burn``: burners run beside the command, stop after it, never outlive
the wrapper, and the command's exit status is passed on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
MARK = "parent = int(sys.argv[1])"

#: A command that counts the burners beside it (children of its own parent, the wrapper)
#: and the CPU time one of them has used, then exits with status 3.
COUNT = f"""
import os, sys, time
def burners(ppid):
    out = []
    for pid in os.listdir('/proc'):
        if not pid.isdigit():
            continue
        try:
            cmd = open(f'/proc/{{pid}}/cmdline', 'rb').read().decode(errors='replace')
            stat = open(f'/proc/{{pid}}/stat').read().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if {MARK!r} in cmd and int(stat[1]) == ppid and int(pid) != os.getpid():
            out.append(int(pid))
    return out
time.sleep(0.5)
found = burners(os.getppid())
print(len(found), flush=True)
sys.exit(3)
"""


def _burners_alive(pids: list[int]) -> list[int]:
    alive = []
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if MARK in cmd and state != "Z":
            alive.append(pid)
    return alive


def _all_burners() -> list[int]:
    return _burners_alive([int(p) for p in os.listdir("/proc") if p.isdigit()])


pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


def test_burners_run_beside_the_command_and_stop_after_it():
    before = set(_all_burners())
    proc = subprocess.run([sys.executable, "-m", "compare.run.burn", "--procs", "2", "--",
                           sys.executable, "-c", COUNT], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr  # the command's status
    assert proc.stdout.strip() == "2"
    assert "2 CPU-burning process(es)" in proc.stderr and "exited with 3" in proc.stderr
    assert set(_all_burners()) <= before  # none left behind


def test_burners_exit_when_the_wrapper_is_killed():
    before = set(_all_burners())
    wrapper = subprocess.Popen([sys.executable, "-m", "compare.run.burn", "--procs", "2", "--",
                                sys.executable, "-c", "import time; time.sleep(60)"],
                               cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        mine: list[int] = []
        while time.monotonic() < deadline and len(mine) < 2:
            time.sleep(0.2)
            mine = sorted(set(_all_burners()) - before)
        assert len(mine) == 2
        wrapper.send_signal(signal.SIGKILL)
        wrapper.wait(10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and _burners_alive(mine):
            time.sleep(0.2)
        assert _burners_alive(mine) == []
    finally:
        if wrapper.poll() is None:
            wrapper.kill()
        subprocess.run(["pkill", "-f", "import time; time.sleep(60)"], check=False)


def test_usage_errors():
    proc = subprocess.run([sys.executable, "-m", "compare.run.burn", "--procs", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no command given" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "compare.run.burn", "--procs", "0", "--",
                           "no-such-command-xyz"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 127 and "command not found" in proc.stderr


# ----------------------------------------------------------------------------- loadcheck
def test_loadcheck_compares_two_sweeps(tmp_path, capsys):
    """The same folder against itself agrees; a run whose CPU time doubled is named."""
    import shutil

    from compare.cli.main import main as splam
    from compare.core.record import load_record, save_record
    from compare.report.loadcheck import main as loadcheck

    ref = tmp_path / "idle"
    assert splam(["scale", "--family", "coverage", "--sizes", "20", "30", "40", "--methods",
                  "hybrid", "ekf_slam", "--steps", "30", "--out", str(ref), "--jobs", "0",
                  "--quiet", "--no-figures"]) == 0
    capsys.readouterr()
    assert loadcheck([str(ref), str(ref)]) == 0
    out = capsys.readouterr().out
    assert "CPU slopes and ratios agree" in out and "M = 40" in out and "diff +0.000" in out
    other = tmp_path / "loaded"
    shutil.copytree(ref, other)
    for path in (other / "runs").glob("ekf_slam*.npz"):
        rec = load_record(path)
        if rec.spec.dataset.size == 40:
            rec.metrics["cpu_step_median_full_us"] *= 2.0
            save_record(path, rec)
    assert loadcheck([str(ref), str(other)]) == 1
    out = capsys.readouterr().out
    assert "change -50.0%  <-- beyond +/-25%" in out
    assert loadcheck([str(ref), str(tmp_path / "nothing")]) == 2
