"""Integrity of two defaults: what a closed-loop policy can reach, and the batch start.

1. A planning policy of ``splam separation`` gets a random stream of its own (not a spawn
   of the dataset's seed sequence, so its generator cannot rebuild the world) and copies,
   not shared objects, of what it may see: walking the object graph from everything it
   receives, forward (``gc.get_referents``) *and* backward (``gc.get_referrers``), never
   reaches the world dataset, its truth or the simulator's state.
2. ``BatchMapper`` starts by default from the values that converge on the shipped real
   data, and an optimum that did not converge is never final without a warning.
"""

from __future__ import annotations

import enum
import gc
import inspect
import types
import warnings

import numpy as np
import pytest

import compare.run.closedloop as CL
from compare.data import policies as P
from compare.run.closedloop import closed_loop_world, policy_rng, run_closed_loop
from hybrid.contract import Mapper
from hybrid.data import Dataset

SEED = 4
STEPS = 40  # >= 3 policy calls, enough for the walk; t stays small


# ============================================================================ helpers
#: the program, not data handed to the policy: shared by every object of the interpreter
_PROGRAM = (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType,
            types.MethodType, types.BuiltinMethodType, types.CodeType, types.FrameType,
            types.CellType, types.GetSetDescriptorType, types.MemberDescriptorType,
            types.WrapperDescriptorType, types.MethodWrapperType, types.MethodDescriptorType,
            types.MappingProxyType, property, staticmethod, classmethod, enum.Enum)


def _is_program(o: object) -> bool:
    """Singletons of the interpreter or the program (skipped by the walk).

    Modules, classes, functions and their descriptors, frames (``sys._getframe`` is
    outside the interface), enum members, ``None``/booleans, ``...``, the cached small ints,
    one-character strings and the empty str/bytes/tuple/frozenset. A ``MappingProxyType``
    is taken for a class ``__dict__`` view (the view's ``stats`` is one too: its keys and
    values are followed, see :func:`_forward`).
    """
    if o is None or isinstance(o, bool):
        return True
    if isinstance(o, int) and -5 <= o <= 256:
        return True
    if isinstance(o, str | bytes | tuple | frozenset) and len(o) == 0 or (
            isinstance(o, str) and len(o) == 1) or o is Ellipsis or o is NotImplemented:
        return True
    return isinstance(o, _PROGRAM)


def _forward(o: object) -> list[object]:
    """Objects ``o`` refers to (arrays: also their ``base``; a view: its stats' items)."""
    out = list(gc.get_referents(o))
    if isinstance(o, np.ndarray) and o.base is not None:
        out.append(o.base)
    if isinstance(o, P.MapperView):  # its stats proxy is skipped as a class-dict view
        out.extend(o.stats.keys())
        out.extend(o.stats.values())
    return out


def _referrers_index(skip: set[int]) -> dict[int, list[object]]:
    """``gc.get_referrers`` for every object at once: id -> the tracked objects that refer
    to it (one pass over the heap instead of one per object), ``skip`` ids left out."""
    index: dict[int, list[object]] = {}
    heap = gc.get_objects()
    skip = skip | {id(heap), id(index)}
    for o in heap:
        if id(o) in skip or isinstance(o, types.FrameType):
            continue
        for r in gc.get_referents(o):
            index.setdefault(id(r), []).append(o)
    del heap
    return index


def undirected_walk(roots: list[object], *, depth: int, exclude: set[int],
                    limit: int = 500_000) -> dict[int, object]:
    """Every object within ``depth`` hops of ``roots``, a hop following a reference either
    way (:func:`_forward`, and the referrers ``gc.get_referrers`` gives, from
    :func:`_referrers_index`), skipping :func:`_is_program` objects and those in ``exclude``
    (ids: the test's own containers).

    Returns
    -------
    dict
        id -> object, the roots included.
    """
    seen: dict[int, object] = {}
    frontier = [o for o in roots if not _is_program(o)]
    own = {id(seen), id(frontier), id(roots), id(exclude)}
    index = _referrers_index(own | exclude)
    own.add(id(index))
    for o in frontier:
        seen[id(o)] = o
    for _ in range(depth):
        nxt: list[object] = []
        own.add(id(nxt))
        for o in frontier:
            for r in [*_forward(o), *index.get(id(o), ())]:
                i = id(r)
                if i in seen or i in own or i in exclude or _is_program(r):
                    continue
                seen[i] = r
                nxt.append(r)
        assert len(seen) < limit, "walk did not finish"
        frontier = nxt
    return seen


#: the simulator's state, recorded by the patched loop (excluded from the walk by id)
_SIM: dict[str, object] = {}


class _SpyPolicy(P.RandomWaypointPolicy):
    """The random-waypoint policy (it draws from its generator), recording what it got."""

    name = "spy_integrity"
    got: list[tuple[object, ...]] = []

    def control(self, view, t):
        if t in (0, 7, STEPS - 1):
            type(self).got.append((self, view, t))
        return super().control(view, t)


@pytest.fixture
def spied(monkeypatch):
    """A closed loop run with :class:`_SpyPolicy`, the simulator's state in ``_SIM``."""
    _SIM.clear()
    _SpyPolicy.got = []
    real_world, real_loop = CL.closed_loop_world, CL._loop

    def world(rng, **kw):
        out = real_world(rng, **kw)
        _SIM.update(world=out, rng_world=rng)
        return out

    def loop(m, pol, limits, world_ds, Q, sightings, true_poses, pose_means, controls, odo,
             offsets, lists, times, view_info, rng_path, rng_z, **kw):
        _SIM.update(mapper=m, limits=limits, Q=Q, sightings=sightings, true_poses=true_poses,
                    pose_means=pose_means, controls=controls, odo=odo, offsets=offsets,
                    lists=lists, times=times, rng_path=rng_path, rng_z=rng_z)
        try:
            return real_loop(m, pol, limits, world_ds, Q, sightings, true_poses, pose_means,
                             controls, odo, offsets, lists, times, view_info, rng_path, rng_z,
                             **kw)
        finally:
            _SIM["policy_calls"] = list(_SpyPolicy.got)

    monkeypatch.setattr(CL, "closed_loop_world", world)
    monkeypatch.setattr(CL, "_loop", loop)
    monkeypatch.setitem(P.POLICIES, _SpyPolicy.name, _SpyPolicy)
    return _SIM


def _regenerated_worlds(entropy: object, spawn_key: tuple[int, ...]) -> list[Dataset]:
    """Worlds built as the closed loop builds them, from every generator one can make of
    a seed sequence's ``entropy`` and ``spawn_key``: its own stream, its parent's
    children 0-3 (siblings), its own children 0-3, and ``entropy`` as a plain seed."""
    kw = {k: v.default for k, v in inspect.signature(run_closed_loop).parameters.items()
          if k in inspect.signature(closed_loop_world).parameters and k != "rng"}
    seqs = [np.random.SeedSequence(entropy, spawn_key=spawn_key)]
    parent = spawn_key[:-1]
    seqs += [np.random.SeedSequence(entropy, spawn_key=parent + (i,)) for i in range(4)]
    seqs += [np.random.SeedSequence(entropy, spawn_key=spawn_key + (i,)) for i in range(4)]
    seqs += [np.random.SeedSequence(entropy, spawn_key=(i,)) for i in range(4)]
    out = [closed_loop_world(np.random.default_rng(s), **kw) for s in seqs]
    if isinstance(entropy, int) and entropy < 2**64:  # a plain seed: its spawned children
        out += [closed_loop_world(c, **kw) for c in np.random.default_rng(entropy).spawn(4)]
    return out


def _rebuilds(world: Dataset, entropy: object, spawn_key: tuple[int, ...]) -> bool:
    return any(np.array_equal(w.true_landmarks, world.true_landmarks)
               for w in _regenerated_worlds(entropy, spawn_key))


# ============================================================================ the stream
def test_policy_stream_is_its_own_and_deterministic():
    rng = np.random.default_rng(SEED)
    g = policy_rng(rng)
    ss = g.bit_generator.seed_seq
    assert tuple(ss.spawn_key) == ()
    assert ss.entropy != SEED and ss.entropy.bit_length() > 200  # a digest, not the seed
    assert rng.bit_generator.seed_seq.n_children_spawned == 0  # not a spawn of rng
    # bit for bit per seed, different across seeds and from every child of the dataset's
    a = policy_rng(np.random.default_rng(SEED)).random(8)
    np.testing.assert_array_equal(g.random(8), a)
    assert not np.array_equal(policy_rng(np.random.default_rng(SEED + 1)).random(8), a)
    for c in np.random.default_rng(SEED).spawn(4):
        assert not np.array_equal(c.random(8), a)
    # spawned datasets generators (explicit mapper seed) get distinct streams too
    k0, k1 = np.random.default_rng(SEED).spawn(2)
    assert not np.array_equal(policy_rng(k0).random(8), policy_rng(k1).random(8))


def test_the_world_cannot_be_rebuilt_from_the_policy(spied):
    run = run_closed_loop(np.random.default_rng(SEED), policy=_SpyPolicy.name, n_steps=STEPS)
    world = spied["world"]
    assert len(spied["policy_calls"]) == 3
    pol = spied["policy_calls"][0][0]
    ss = pol.rng.bit_generator.seed_seq
    np.testing.assert_array_equal(world.true_landmarks, run.dataset.true_landmarks)
    # the attack of the issue, on the generator the policy got: fails
    assert not _rebuilds(world, ss.entropy, tuple(ss.spawn_key))
    # ... and on every integer the policy can reach, each taken as a seed
    ints = {int(o) for _, view, t in spied["policy_calls"]
            for o in [t, *gc.get_referents(view), *_walk_forward(pol, view)]
            if isinstance(o, int | np.integer) and not isinstance(o, bool)}
    ints |= {int(x) for x in np.asarray(ss.entropy, dtype=object).ravel()}
    for s in sorted(ints)[:64]:
        if 0 <= s < 2**64:
            assert not _rebuilds(world, s, ())
    # the test can fail: the same attack on a spawned child (the old policy stream) works
    child = np.random.default_rng(SEED).spawn(4)[3]
    cs = child.bit_generator.seed_seq
    assert _rebuilds(world, cs.entropy, tuple(cs.spawn_key))


def _walk_forward(*roots: object) -> list[object]:
    seen: dict[int, object] = {}
    stack = list(roots)
    while stack:
        o = stack.pop()
        if id(o) in seen or _is_program(o):
            continue
        seen[id(o)] = o
        stack.extend(_forward(o))
    return list(seen.values())


# ============================================================================ the objects
def _forbidden(sim: dict[str, object], run_ds: Dataset) -> dict[int, str]:
    """id -> name of everything the policy must not reach."""
    world = sim["world"]
    out = {id(world): "world dataset", id(world.true_landmarks): "world.true_landmarks",
           id(world.domain): "world.domain", id(run_ds): "recorded dataset",
           id(run_ds.true_poses): "recorded true_poses",
           id(run_ds.true_landmarks): "recorded true_landmarks"}
    if world.true_poses is not None:
        out[id(world.true_poses)] = "world.true_poses"
    if world.meta is not None:
        out[id(world.meta)] = "world.meta"
    for k in ("mapper", "limits", "Q", "sightings", "true_poses", "pose_means", "controls",
              "odo", "offsets", "lists", "times", "rng_path", "rng_z", "rng_world"):
        out[id(sim[k])] = f"simulator {k}"
    m = sim["mapper"]
    assert isinstance(m, Mapper)
    out[id(m.info)] = "mapper.info"
    out[id(m.info.domain)] = "mapper.info.domain"
    return out


def test_nothing_the_policy_receives_leads_to_the_world(spied):
    run = run_closed_loop(np.random.default_rng(SEED), policy=_SpyPolicy.name, n_steps=STEPS)
    forbidden = _forbidden(spied, run.dataset)
    calls = spied["policy_calls"]
    assert len(calls) == 3
    # the walk starts from what the policy holds and was handed, at each recorded call
    # (old views are kept alive by the record: the walk starts from all of them)
    roots: list[object] = []
    for pol, view, t in calls:
        roots += [pol, view, t, pol.rng, pol.limits, pol.domain]
        roots += [getattr(view, f) for f in P.MapperView.__slots__]
    exclude = {id(spied), id(calls), id(_SpyPolicy.got), id(forbidden)}
    exclude |= {id(c) for c in calls}
    found = undirected_walk(roots, depth=6, exclude=exclude)
    # the walk saw what the policy holds (its generator's seed sequence, every view's
    # arrays and stats), and more than that
    pol0, view0, _ = calls[0]
    for o in (pol0.rng.bit_generator.seed_seq, view0.mean, view0.info.domain,
              *view0.stats.values()):
        assert id(o) in found
    assert len(found) > 150
    hit = sorted({forbidden[i] for i in found if i in forbidden})
    assert not hit, f"the policy reaches {hit}"
    assert not any(isinstance(o, Dataset | Mapper) for o in found.values())
    gens = [o for o in found.values() if isinstance(o, np.random.Generator)]
    assert gens == [calls[0][0].rng]
    # the floats the policy holds are its own objects, equal to the simulation's values
    pol = calls[0][0]
    assert pol.limits == spied["limits"] and pol.limits is not spied["limits"]
    assert pol.limits.speed is not spied["limits"].speed
    assert pol.domain == spied["world"].domain and pol.domain is not spied["world"].domain


def test_the_walk_finds_a_shared_object():
    """The walk is able to fail: from an object the world also holds it reaches the world."""
    world = closed_loop_world(np.random.default_rng(0), side=16.0, cell_size=0.5,
                              n_landmarks=10, n_anchors=4, boundary_margin=0.1, max_range=4.0,
                              min_range=0.5, sigma_range=0.1, sigma_bearing=0.02,
                              odometry_sigma=(0.02, 0.01, 0.005), speed=0.5, dt=1.0,
                              min_turn_radius=1.0)
    shared = world.info  # shares the world's domain grid and range float
    found = undirected_walk([shared.domain], depth=3, exclude=set())
    assert id(world) in found
    found = undirected_walk([shared.max_range], depth=3, exclude=set())
    assert id(world) in found
    mine = P.read_only_info(world.info)
    found = undirected_walk([mine, mine.domain, mine.max_range, mine.initial_pose],
                            depth=6, exclude=set())
    assert id(world) not in found and id(world.true_landmarks) not in found


def test_detached_copies_share_nothing():
    from hybrid.data import Grid

    g = Grid(0.0, 0.0, 12.5, 10.0, 1000, 300)
    d = P.detached(g)
    assert d == g and d is not g
    for f in ("x_min", "x_max", "y_max", "nx", "ny"):
        assert getattr(d, f) is not getattr(g, f) or _is_program(getattr(g, f))
    a = np.arange(4.0)
    b = P.detached(a)
    assert b.base is None and not b.flags.writeable and np.shares_memory(a, b) is False
    x = 0.1 + 0.2
    assert P.detached(x) == x and P.detached(x) is not x
    k = "updates_accepted"
    assert P.detached(k) == k and P.detached(k) is not k
    assert P.detached((x, 1000))[1] == 1000
    with pytest.raises(TypeError, match="cannot detach"):
        P.detached(object())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        P.detached({"a": [1.5, None, True]})


# ============================================================================ batch start
def _lm(ds: Dataset, **config: object) -> tuple[dict[str, float], list[warnings.WarningMessage]]:
    """LM's stats on the whole of ``ds`` (no marginals) and the warnings of ``finish``."""
    from baselines.gtsam_smoothers import BatchConfig, BatchMapper

    m = BatchMapper(ds.info, BatchConfig(pose_covariance=False, landmark_covariance=False,
                                         **config))  # type: ignore[arg-type]
    for s in ds.steps():
        m.step(s)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m.finish()
    return m.stats(), list(caught)


def test_batch_defaults_to_the_isam2_start_and_warns_when_unconverged():
    from baselines.gtsam_smoothers import BatchConfig, BatchMapper, ConvergenceWarning
    from compare.core.methods import COMPARISON_DEFAULTS

    assert BatchConfig().init == "isam2"
    assert BatchConfig(init="dead_reckoning").init == "dead_reckoning"  # still selectable
    assert COMPARISON_DEFAULTS["batch"]["init"] == BatchConfig().init
    from tests._simdata import circle_dataset

    ds = circle_dataset(rng=np.random.default_rng(0), n_steps=60)  # LM from DR: 5 iterations
    st, caught = _lm(ds)
    assert st["lm_converged"] == 1.0 and not caught
    assert st["lm_last_relative_decrease"] <= BatchConfig().relative_error_tol
    # stopped by max_iterations while still decreasing: converged 0, and a warning that
    # says so (also when the limit is reached exactly at the last allowed iteration)
    for it in (1, 2, 3):
        st, caught = _lm(ds, init="dead_reckoning", max_iterations=it)
        assert st["lm_iterations"] == it and st["lm_converged"] == 0.0
        assert st["lm_last_relative_decrease"] > BatchConfig().relative_error_tol
        assert [w.category for w in caught] == [ConvergenceWarning]
        msg = str(caught[0].message)
        assert "did not converge" in msg and f"max_iterations={it}" in msg
    # LM that meets its tolerance on its very last allowed iteration is converged
    n = int(_lm(ds, init="dead_reckoning")[0]["lm_iterations"])
    st, caught = _lm(ds, init="dead_reckoning", max_iterations=n)
    assert st["lm_converged"] == 1.0 and not caught
    m = BatchMapper(ds.info)
    assert m.stats().get("lm_converged") is None  # nothing to report before finish()


# The default start on the whole of Victoria Park (LM from iSAM2 converges to 2,339 in a
# few iterations) is checked by tests/test_gtsam_smoothers.py::
# test_victoria_park_batch_full_and_isam2_prefix, which runs that batch anyway; from dead
# reckoning LM stops at its 100 iterations at 105,114 (measured; not rerun here, 20 s).


@pytest.mark.slow
@pytest.mark.parametrize("which", [1, 2])
def test_default_batch_start_converges_on_plaza(which):
    """Plaza (range-only): both starts reach the same optimum; the default converges.

    On the first 2,000 steps (the whole files take 90 s per iSAM2 start; measured on the
    whole files: Plaza1 135.609 from either start in 3 / 6 iterations, Plaza2 149.717 in
    4 / 9)."""
    from compare.data.datasets import plaza

    ds = plaza(which).truncated(2000)
    st, caught = _lm(ds)
    dr, _ = _lm(ds, init="dead_reckoning")
    assert st["lm_converged"] == 1.0 and not caught, st
    assert dr["lm_converged"] == 1.0
    assert abs(st["lm_final_error"] - dr["lm_final_error"]) < 1e-6 * dr["lm_final_error"]
    print(f"plaza{which}: isam2 start {st['lm_iterations']:.0f} it, {st['lm_initial_error']:.6g}"
          f" -> {st['lm_final_error']:.6g}; dead reckoning {dr['lm_iterations']:.0f} it, "
          f"{dr['lm_initial_error']:.6g} -> {dr['lm_final_error']:.6g}")
