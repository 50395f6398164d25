"""Run a command beside CPU-burning processes: a loaded machine on demand.

``python -m compare.run.burn --procs 2 -- .venv/bin/splam main --out results/loaded`` starts
two processes that each spin one core, runs the command, then stops them, also when the
command fails or is interrupted, and exits with the command's status. Each burner also
exits by itself within a fraction of a second once this process is gone (killed with
``-9``), so none outlives it.

Used to check that timings survive load (README, "Timings on a shared machine"): the
same sweep run idle and beside burners gives the same per-step CPU times, slopes and
ratios, while its wall times grow.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence

__all__ = ["BURNER", "start_burners", "stop_burners", "main"]

#: The burner: spins until its parent is no longer the wrapper whose pid it was given (the
#: wrapper is gone, even if it died before the burner started) or it is terminated.
BURNER = ("import os, sys\n"
          "parent = int(sys.argv[1])\n"
          "while os.getppid() == parent:\n"
          "    for _ in range(200_000):\n"
          "        pass\n")


def start_burners(n: int) -> list[subprocess.Popen]:
    """Start ``n`` CPU-burning child processes (each spins one core)."""
    if n < 0:
        raise ValueError(f"--procs must be >= 0, got {n}")
    me = str(os.getpid())
    return [subprocess.Popen([sys.executable, "-c", BURNER, me]) for _ in range(n)]


def stop_burners(procs: Sequence[subprocess.Popen], timeout: float = 5.0) -> None:
    """Terminate the burners and wait for them (kill those that do not stop)."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    end = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m compare.run.burn [--procs N] -- COMMAND ...``; returns the command's status."""
    p = argparse.ArgumentParser(
        prog="python -m compare.run.burn",
        description="Run COMMAND beside N CPU-burning processes, then stop them.")
    p.add_argument("--procs", type=int, default=2,
                   help="burning processes, one core each (default 2)")
    p.add_argument("command", nargs=argparse.REMAINDER,
                   help="the command to run, after --")
    args = p.parse_args(argv)
    cmd = list(args.command)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        p.error("no command given (python -m compare.run.burn --procs 2 -- COMMAND ...)")
    if args.procs < 0:
        p.error(f"--procs must be >= 0, got {args.procs}")
    burners = start_burners(args.procs)
    print(f"burn: {args.procs} CPU-burning process(es) "
          f"{[b.pid for b in burners]} beside: {' '.join(cmd)}", file=sys.stderr, flush=True)
    child: subprocess.Popen | None = None

    def forward(signum, _frame):
        if child is not None and child.poll() is None:
            child.send_signal(signum)

    old = signal.signal(signal.SIGTERM, forward)
    try:
        child = subprocess.Popen(cmd)
        while True:
            try:
                rc = child.wait()
                break
            except KeyboardInterrupt:  # the child got the same Ctrl-C: wait for it to end
                continue
    except FileNotFoundError:
        print(f"burn: command not found: {cmd[0]}", file=sys.stderr)
        rc = 127
    finally:
        signal.signal(signal.SIGTERM, old)
        stop_burners(burners)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"burn: burners stopped; command exited with {rc} (1-minute load {load:.2f})",
          file=sys.stderr)
    return 128 - rc if rc < 0 else rc


if __name__ == "__main__":
    sys.exit(main())
