"""Every command shown in README.md runs (design 8: every README example is an executable claim).

The README's fenced code blocks are parsed; every line that runs ``splam`` (or
``.venv/bin/splam``) is run through :func:`compare.cli.main.main` in a temporary folder
at a tiny size, and every ``make TARGET`` line must name a target of the Makefile.
A README edit therefore cannot silently break an example.

The tiny form of a ``splam`` command (:func:`tiny_argv`):

==================  ============================================================
``--steps``         set to :data:`TINY_STEPS` (added to compare, scale, paper, simulate)
``--seeds``         set to 1
``--sizes``         the i-th size becomes ``TINY_SIZES[i]`` (at most 3 sizes)
``--jobs N``        kept, at most 2
``--out DIR``       the same relative path inside the temporary folder (added if absent)
``-o/--output F``   the file name inside the temporary folder
``--scheduler A``   the address of a local Dask cluster started for the test
``--quiet``         added to the sweeps; ``--no-figures`` to compare and scale
``main``            ``--quick`` added
``anchors``         ``--steps`` :data:`ANCHOR_STEPS`, ``--counts`` the first two of
                    :data:`ANCHOR_COUNTS`, ``--min-sightings 2`` (anchors need sightings)
==================  ============================================================

The README's benchmark-comparison commands (``python -m pytest ... --benchmark-save``
and ``pytest-benchmark compare``) are run in order by
:func:`test_readme_benchmark_comparison_runs` on the smallest hybrid benchmark, with
their storage in a temporary folder.

A command with a placeholder (``...``, ``DIR``, ``FILE``, ``HOST`` outside a
scheduler address) or an unknown sub-command has no tiny form and fails its
test: write the README example as a complete command.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from compare.cli.main import main

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"
MAKEFILE = ROOT / "Makefile"

TINY_STEPS = 12
ANCHOR_STEPS = 300
ANCHOR_COUNTS = (2, 3)
TINY_SIZES = (20, 30, 40)
MAX_JOBS = 2
#: sub-commands and what their tiny form adds
SWEEPS = {"compare": ["--quiet", "--no-figures"], "scale": ["--quiet", "--no-figures"],
          "paper": ["--quiet"], "main": ["--quiet", "--quick"],
          "anchors": ["--quiet", "--no-figures"],
          "separation": ["--quiet", "--no-figures"],
          "gate": ["--quiet", "--no-figures"],
          "stochastic": ["--quiet", "--no-figures"]}
PLACEHOLDER = re.compile(r"^(\.\.\.|DIR|FILE|PATH|NAME|METHOD|HOST(:\d+)?)$")


@dataclass(frozen=True)
class Command:
    """One command line of a README code block."""

    line: int
    tokens: tuple[str, ...]

    @property
    def text(self) -> str:
        return shlex.join(self.tokens)


def fenced_commands(text: str, keep) -> list[Command]:
    """The lines of fenced code blocks whose shell tokens satisfy ``keep(tokens)``."""
    out, in_block = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            in_block = not in_block
            continue
        if not in_block:
            continue
        tokens = tuple(shlex.split(line, comments=True))
        if tokens and keep(tokens):
            out.append(Command(n, tokens))
    return out


def readme_commands(text: str) -> list[Command]:
    """Lines of fenced code blocks that run ``splam``, ``.venv/bin/splam`` or ``make``."""
    return fenced_commands(text, lambda t: t[0] in ("splam", "make") or t[0].endswith("/splam"))


class NoTinyForm(ValueError):
    """The command cannot be shrunk to a tiny run."""


def _options(tokens: list[str]) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """Split ``tokens`` into positionals (before the first option) and ``(option, values)``."""
    pos: list[str] = []
    opts: list[tuple[str, list[str]]] = []
    for t in tokens:
        if t.startswith("-") and not re.fullmatch(r"-\d+(\.\d*)?", t):
            opts.append((t, []))
        elif opts:
            opts[-1][1].append(t)
        else:
            pos.append(t)
    return pos, opts


def tiny_argv(tokens: tuple[str, ...] | list[str], tmp: Path, scheduler: str | None = None
              ) -> list[str]:
    """The tiny form of a README ``splam`` command (see the module docstring).

    Raises
    ------
    NoTinyForm
        A placeholder, an unknown sub-command, or too many sizes.
    """
    args = list(tokens[1:])
    if "--help" in args or "-h" in args:
        return args
    for t in args:
        if PLACEHOLDER.match(t):
            raise NoTinyForm(f"placeholder {t!r}: write the example as a complete command")
    pos, opts = _options(args)
    if not pos:
        raise NoTinyForm("no sub-command")
    sub = pos[0]
    if sub == "dataset":
        if pos[1:2] != ["info"] or len(pos) != 3 or opts:
            raise NoTinyForm(f"unknown dataset command {pos[1:]}")
        return args
    if sub not in (*SWEEPS, "simulate"):
        raise NoTinyForm(f"no tiny form known for 'splam {sub}'")
    if len(pos) != 1:
        raise NoTinyForm(f"unexpected positional arguments {pos[1:]}")
    new: list[tuple[str, list[str]]] = []
    have = {o for o, _ in opts}
    for opt, vals in opts:
        if opt == "--steps":
            vals = [str(ANCHOR_STEPS if sub == "anchors" else TINY_STEPS)]
        elif opt == "--counts":
            vals = [str(k) for k in ANCHOR_COUNTS[:max(1, min(len(vals), 2))]]
        elif opt == "--min-sightings":
            vals = ["2"]
        elif opt == "--seeds":
            vals = ["1"]
        elif opt == "--sizes":
            if len(vals) > len(TINY_SIZES):
                raise NoTinyForm(f"more than {len(TINY_SIZES)} sizes")
            vals = [str(s) for s in TINY_SIZES[:len(vals)]]
        elif opt == "--jobs":
            vals = [str(min(int(vals[0]), MAX_JOBS))]
        elif opt == "--out":
            if Path(vals[0]).is_absolute():
                raise NoTinyForm("absolute --out path")
            vals = [str(tmp / vals[0])]
        elif opt in ("-o", "--output"):
            vals = [str(tmp / Path(vals[0]).name)]
        elif opt == "--scheduler":
            if scheduler is None:
                raise NoTinyForm("--scheduler needs a cluster")
            vals = [scheduler]
        new.append((opt, vals))
    if "--steps" not in have and sub != "main":
        new.append(("--steps", [str(ANCHOR_STEPS if sub == "anchors" else TINY_STEPS)]))
    if sub == "anchors":
        if "--counts" not in have:
            new.append(("--counts", [str(k) for k in ANCHOR_COUNTS]))
        if "--min-sightings" not in have:
            new.append(("--min-sightings", ["2"]))
    if sub in SWEEPS:
        if "--out" not in have:
            new.append(("--out", [str(tmp / "out")]))
        if "--jobs" not in have and "--scheduler" not in have:
            new.append(("--jobs", ["0"]))
        new.extend((o, []) for o in SWEEPS[sub] if o not in have)
    return [sub, *[t for o, vals in new for t in (o, *vals)]]


COMMANDS = readme_commands(README.read_text())
SPLAM_COMMANDS = [c for c in COMMANDS if c.tokens[0] != "make"]
MAKE_COMMANDS = [c for c in COMMANDS if c.tokens[0] == "make"]


def _makefile_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z0-9_.-]+)\s*:(?!=)", MAKEFILE.read_text(), flags=re.M))


def test_readme_has_the_commands_it_promises():
    subs = {c.tokens[1] for c in SPLAM_COMMANDS if len(c.tokens) > 1}
    assert {"compare", "scale", "paper", "anchors", "simulate", "dataset", "--help"} <= subs, \
        subs
    assert {"main", "test"} <= {c.tokens[1] for c in MAKE_COMMANDS}


def test_readme_exit_status_table_and_limits_match_the_code():
    """The README's exit-status table lists the statuses the commands return, and the size
    limits it states are the ones the options enforce."""
    from compare.cli.options import EXIT_CODES, MAX_SEEDS
    from compare.data.scenarios import MAX_SIZE, MAX_STEPS

    text = README.read_text()
    assert [int(c) for c in re.findall(r"^\| (\d+) \|", text, flags=re.M)] == sorted(EXIT_CODES)
    for option, limit in (("--steps", MAX_STEPS), ("--sizes", MAX_SIZE), ("--seeds", MAX_SEEDS)):
        assert f"`{option}` (1 to {limit:,}" in " ".join(text.split()), option


def test_tiny_form_rules(tmp_path):
    assert tiny_argv(["splam", "scale", "--family", "density", "--sizes", "100", "1000",
                      "--seeds", "3", "--jobs", "8"], tmp_path) == [
        "scale", "--family", "density", "--sizes", "20", "30", "--seeds", "1", "--jobs", "2",
        "--steps", "12", "--out", str(tmp_path / "out"), "--quiet", "--no-figures"]
    assert tiny_argv(["splam", "compare", "--out", "r/x", "--resume"], tmp_path)[:3] == [
        "compare", "--out", str(tmp_path / "r/x")]
    for bad in (["splam", "compare", "...", "--jobs", "2"], ["splam", "compare", "--out", "DIR"],
                ["splam", "compare", "--scheduler", "tcp://HOST:8786"],
                ["splam", "frobnicate"], ["splam", "scale", "--sizes", "1", "2", "3", "4"]):
        with pytest.raises(NoTinyForm):
            tiny_argv(bad, tmp_path)


@pytest.mark.parametrize("cmd", MAKE_COMMANDS, ids=lambda c: f"L{c.line}: {c.text}")
def test_make_targets_exist(cmd):
    targets = _makefile_targets()
    for target in cmd.tokens[1:]:
        if not target.startswith("-"):
            assert target in targets, f"README line {cmd.line}: no Makefile target {target!r}"


@pytest.fixture(scope="module")
def dask_scheduler():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        yield cluster.scheduler_address


def _run_files(out: Path) -> dict[str, int]:
    runs = out / "runs"
    return {p.name: p.stat().st_mtime_ns for p in runs.iterdir()} if runs.is_dir() else {}


@pytest.mark.parametrize("cmd", SPLAM_COMMANDS, ids=lambda c: f"L{c.line}: {c.text}")
def test_readme_command_runs(cmd, tmp_path, monkeypatch, capsys, request):
    monkeypatch.chdir(tmp_path)
    scheduler = request.getfixturevalue("dask_scheduler") if "--scheduler" in cmd.tokens \
        else None
    try:
        argv = tiny_argv(cmd.tokens, tmp_path, scheduler)
    except NoTinyForm as exc:
        pytest.fail(f"README line {cmd.line}: `{cmd.text}` has no tiny form: {exc}")
    where = f"README line {cmd.line}: `{cmd.text}` as `splam {shlex.join(argv)}`"
    if "--help" in argv or "-h" in argv:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0, where
        assert "exit status" in capsys.readouterr().out
        return
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 0, f"{where}: exit status {rc}\n{err}"
    if argv[0] not in SWEEPS:
        return
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else tmp_path / "out"
    parts = {"main": [out / "compare", out / "scale"],
             "anchors": [out / "reference", out / "sweep"]}.get(argv[0], [out])
    for part in parts:
        res = json.loads((part / "results.json").read_text())
        assert res["runs"] and all(r["status"] == "ok" for r in res["runs"]), where
    if "--resume" in argv:  # again: the recorded runs are kept, nothing runs twice
        before = _run_files(out)
        assert main(argv) == 0, where
        assert _run_files(out) == before, where


# ============================================================================ benchmarks
#: The benchmark the README's comparison commands are run on in the test (the smallest).
TINY_BENCH = "coverage_step_map_full_100 and hybrid"


def readme_benchmark_commands(text: str) -> list[Command]:
    """Lines of fenced code blocks that save (``pytest ... --benchmark-save``) or compare
    (``pytest-benchmark compare``) benchmark runs."""
    return fenced_commands(text, lambda t: (t[0].endswith("pytest-benchmark") and "compare" in t)
                           or ("pytest" in t and any(a.startswith("--benchmark-save") for a in t)))


def _tiny_bench_argv(tokens: tuple[str, ...], storage: Path) -> list[str]:
    """The README benchmark command on :data:`TINY_BENCH`, storing in ``storage``."""
    exe, args = tokens[0], list(tokens[1:])
    bindir = Path(sys.executable).parent
    store = f"file://{storage}"
    if exe.endswith("pytest-benchmark"):
        return [str(bindir / "pytest-benchmark"), "--storage", store, *args]
    assert exe.endswith("python"), exe
    return [sys.executable, *args, "-k", TINY_BENCH, f"--benchmark-storage={store}",
            "-p", "no:cacheprovider", "-q"]


BENCH_COMMANDS = readme_benchmark_commands(README.read_text())


def test_readme_benchmark_comparison_runs(tmp_path):
    assert [("compare" in c.tokens) for c in BENCH_COMMANDS] == [False, False, True], \
        [c.text for c in BENCH_COMMANDS]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    outputs = []
    for cmd in BENCH_COMMANDS:
        argv = _tiny_bench_argv(cmd.tokens, tmp_path / "bench")
        proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, (f"README line {cmd.line}: `{cmd.text}` as "
                                      f"`{shlex.join(argv)}`:\n{proc.stdout}\n{proc.stderr}")
        outputs.append(proc.stdout)
    saved = sorted(p.name for p in (tmp_path / "bench").rglob("*.json"))
    assert saved == ["0001_before.json", "0002_after.json"], saved
    assert "(0001_before)" in outputs[1] and "(NOW)" in outputs[1]  # compared as it ran
    assert "(0001_before)" in outputs[2] and "(0002_after)" in outputs[2]
    assert "hybrid" in outputs[2] and "Median" in outputs[2]


# ============================================================================ hypothesis profiles
#: A fast property test the README's profile commands are run on in the test.
TINY_PROPERTY = ("tests/test_simplex.py", "test_idempotent")


def readme_profile_commands(text: str) -> list[Command]:
    """Lines of fenced code blocks that run the test suite under pytest (not benchmarks)."""
    return fenced_commands(text, lambda t: t[0].endswith("python") and "pytest" in t
                           and not any(a.startswith("--benchmark") for a in t))


PROFILE_COMMANDS = readme_profile_commands(README.read_text())


def test_hypothesis_profiles_are_what_readme_says():
    from hypothesis import settings

    ci = settings.get_profile("ci")
    assert ci.derandomize and ci.database is None
    assert not settings.get_profile("dev").derandomize
    assert settings.get_profile("explore").max_examples == 10 * settings.get_profile(
        "dev").max_examples
    make = MAKEFILE.read_text()
    assert "HYPOTHESIS_PROFILE ?= ci" in make
    assert make.count("--hypothesis-profile=$(HYPOTHESIS_PROFILE)") == 2  # tests, benchmarks
    profiles = [next((a.split("=", 1)[1] for a in c.tokens
                      if a.startswith("--hypothesis-profile=")), "dev") for c in PROFILE_COMMANDS]
    assert profiles == ["ci", "dev", "explore"], [c.text for c in PROFILE_COMMANDS]


@pytest.mark.parametrize("cmd", PROFILE_COMMANDS, ids=lambda c: f"line{c.line}")
def test_readme_profile_command_runs(cmd):
    path, name = TINY_PROPERTY
    args = [a for a in cmd.tokens[1:] if not a.startswith("tests")]
    argv = [sys.executable, *args[args.index("pytest") - 1:], path, "-k", name,
            "-p", "no:cacheprovider", "-q"]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and " passed" in proc.stdout, (
        f"README line {cmd.line}: `{cmd.text}` as `{shlex.join(argv)}`:\n{proc.stdout}\n"
        f"{proc.stderr}")


# ============================================================================ load script
BURN_COMMANDS = fenced_commands(README.read_text(), lambda t: "compare.run.burn" in t)


def test_readme_has_a_burn_command():
    assert BURN_COMMANDS, "README shows no `python -m compare.run.burn` command"


@pytest.mark.parametrize("cmd", BURN_COMMANDS, ids=lambda c: f"line{c.line}")
def test_readme_burn_command_runs(cmd, tmp_path):
    """The README's loaded run, with one burner and the wrapped splam command tiny."""
    tokens = list(cmd.tokens)
    inner = tokens[tokens.index("--") + 1:]
    assert inner[0].endswith("splam"), cmd.text
    argv = [sys.executable, "-m", "compare.run.burn", "--procs", "1", "--", sys.executable, "-m",
            "compare.cli.main", *tiny_argv(inner, tmp_path)]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    where = f"README line {cmd.line}: `{cmd.text}` as `{shlex.join(argv)}`"
    assert proc.returncode == 0, f"{where}:\n{proc.stdout}\n{proc.stderr}"
    out = Path(argv[argv.index("--out") + 1])
    res = json.loads((out / "results.json").read_text())
    assert res["runs"] and all(r["status"] == "ok" for r in res["runs"]), where
    assert res["clock"] == "cpu" and res["load"]["cpu_count"] >= 1
