"""The loop-closure store spilled to disk (frontends.loop_closure.SubmapStore, issue 16): the same submaps back, bit
for bit, the same closures, and no scratch file left behind."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend
from fgslam.errors import InputError
from frontends.loop_closure import GlobalMatch, LoopClosureConfig, LoopClosureDetector, SubmapRef, SubmapStore


def _submaps(n: int, seed: int = 0) -> list[SubmapRef]:
    """Submaps of every shape the store meets: with and without members / point rows, empty, float32 points."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = int(rng.integers(0, 40))
        pts = rng.normal(size=(m, 2)) * 5.0
        if i % 5 == 3:
            out.append(SubmapRef(i, 10 * i, 10 * i + 9, pts.astype(np.float32)))
            continue
        if i % 3 == 0:
            out.append(SubmapRef(i, 10 * i, 10 * i + 9, pts))
            continue
        k = int(rng.integers(1, 6))
        rows = rng.integers(-1, k, size=m) if i % 3 == 1 else None
        out.append(SubmapRef(i, 10 * i, 10 * i + 9, pts, member_keys=10 * i + np.arange(k),
                             members_xyt=rng.normal(size=(k, 3)), point_members=rows))
    return out


def _same(a: SubmapRef, b: SubmapRef) -> None:
    assert (a.id, a.anchor, a.last) == (b.id, b.anchor, b.last)
    for name in ("points_xy", "member_keys", "members_xyt", "point_members"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.reach_m == b.reach_m


@pytest.mark.parametrize("in_memory, cache", [(0, 0), (2, 3), (7, 0)])
def test_spilled_store_returns_the_same_submaps(tmp_path, in_memory, cache):
    subs = _submaps(23)
    with SubmapStore(in_memory=in_memory, directory=str(tmp_path), cache=cache) as store:
        for s in subs:
            store.append(s)
        assert len(store) == len(subs) and store.n_spilled == len(subs) - in_memory
        assert store.scratch is not None and store.scratch.parent == tmp_path and store.scratch.exists()
        for _ in range(2):  # read back twice (the second time from the cache where there is one)
            for i in np.random.default_rng(1).permutation(len(subs)):
                _same(store[int(i)], subs[int(i)])
        _same(store[-1], subs[-1])
        for got, want in zip(store, subs):
            _same(got, want)
        np.testing.assert_array_equal(store.ids, [s.id for s in subs])
        np.testing.assert_array_equal(store.anchors, [s.anchor for s in subs])
        np.testing.assert_array_equal(store.lasts, [s.last for s in subs])
        assert store.reach_m.tolist() == [s.reach_m for s in subs]
        with pytest.raises(IndexError):
            store[len(subs)]
        path = store.scratch
    assert not path.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="closed"):
        store[0]


def test_store_in_memory_writes_no_file(tmp_path):
    store = SubmapStore(in_memory=100, directory=str(tmp_path))
    for s in _submaps(10):
        store.append(s)
    assert store.scratch is None and store.n_spilled == 0 and list(tmp_path.iterdir()) == []


def test_scratch_removed_on_close_error_and_collection(tmp_path, monkeypatch):
    subs = _submaps(6)
    # an error inside the with-block
    with pytest.raises(RuntimeError):
        with SubmapStore(in_memory=1, directory=str(tmp_path)) as store:
            for s in subs:
                store.append(s)
            assert store.scratch.exists()
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    # close()
    store = SubmapStore(in_memory=1, directory=str(tmp_path))
    for s in subs:
        store.append(s)
    path = store.scratch
    store.close()
    assert not path.exists() and store.scratch is None
    store.close()  # twice is fine
    with pytest.raises(InputError, match="closed"):
        store.append(subs[0])
    # garbage collection (the owner of the store is gone)
    store = SubmapStore(in_memory=1, directory=str(tmp_path))
    for s in subs:
        store.append(s)
    assert store.scratch.exists()
    del store
    gc.collect()
    assert list(tmp_path.iterdir()) == []
    # a failing write (disk full) removes the file and raises
    store = SubmapStore(in_memory=1, directory=str(tmp_path))
    store.append(subs[0])
    store.append(subs[1])  # the first spill creates the file
    calls = {"n": 0}
    real = np.lib.format.write_array

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", failing)
    with pytest.raises(OSError, match="No space"):
        store.append(subs[2])
    assert list(tmp_path.iterdir()) == [] and store.scratch is None


class _ShiftMatcher:
    """A matcher whose answer depends on the submap's points (so a wrong read-back changes the result): the guess
    moved by the mean of the submap's points / 100, score from the point count."""

    def __call__(self, submap, points_xy, guess_xyt, window_xy, window_theta):
        pts = np.asarray(submap.points_xy, dtype=float)
        if len(pts) == 0:
            return None
        shift = np.append(pts.mean(axis=0) / 100.0, 0.0)
        return GlobalMatch(np.asarray(guess_xyt) + shift, np.diag([0.01, 0.01, 0.001]), min(1.0, len(pts) / 30.0))


def _revisit(store: SubmapStore) -> tuple[list, list]:
    """A chain that drives out 40 m and back: every 4 poses a submap, queried on the way back."""
    rng = np.random.default_rng(3)
    cfg = LoopClosureConfig(min_scan_gap=10, min_score=0.3, query_distance_m=0.0, min_travel_m=4.0, final_gnc=False)
    det = LoopClosureDetector(cfg, _ShiftMatcher(), submaps=store)
    b = Backend()
    out = np.column_stack([np.arange(41.0), np.zeros(41), np.zeros(41)])
    back = np.column_stack([np.arange(40.0, -1.0, -1.0), np.full(41, 0.5), np.full(41, np.pi)])
    truth = np.vstack([out, back])
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.diag([1e-4, 1e-4, 1e-6]))
    tried = []
    for k in range(1, len(truth)):
        b.add_pose(k, truth[k] + [0.02 * k, 0.0, 0.0])
        b.add_odometry(k - 1, k, se2.between(truth[k - 1], truth[k]), np.diag([0.01, 0.01, 0.001]))
        b.update()
        if k % 4 == 0:
            det.add_submap(SubmapRef(len(det.submaps), k - 3, k, rng.normal(size=(int(rng.integers(5, 40)), 2))),
                           b.pose(k - 3)[:2])
        got = det.query(b, k, rng.normal(size=(20, 2)))
        if det.stats.accepted and got and any(c.accepted for c in got):
            b.update()
            det.refresh(b.pose)
        tried += [(c.query, c.anchor, c.submap, c.score, c.accepted,
                   None if c.measured_xyt is None else tuple(c.measured_xyt)) for c in got]
    return tried, b.estimate().tolist()


def test_detector_with_a_spilled_store_closes_the_same_loops(tmp_path):
    mem_tried, mem_est = _revisit(SubmapStore(in_memory=10**6))
    with SubmapStore(in_memory=0, directory=str(tmp_path), cache=0) as store:
        disk_tried, disk_est = _revisit(store)
        assert store.n_spilled == len(store) > 0
    assert any(t[4] for t in mem_tried), "the scene must close loops"
    assert disk_tried == mem_tried and disk_est == mem_est
    assert list(tmp_path.iterdir()) == []


def test_tunnel_shuttle_run_with_every_submap_spilled_is_the_same(tmp_path, monkeypatch):
    """The radar pipeline on a simulated shuttle (seed 1, 8 m: loop closures tried against old submaps) gives the
    same trajectory and loop statistics with every finished submap on disk as with all of them in memory, and
    leaves no scratch file once the run is over."""
    from fgslam.drivers.tunnel import run_log
    from fgslam.slam.tunnel import TunnelSlamConfig
    from frontends.sim.tunnel import default_config, simulate_tunnel

    log = simulate_tunnel(default_config(seed=1, variant="shuttle", length=8.0)).log
    ref = run_log(log, TunnelSlamConfig())
    monkeypatch.setattr(SubmapStore.__init__, "__defaults__", (0, str(tmp_path), 0))  # spill all, read every time
    spilled, reads = [], []
    spill, read = SubmapStore._spill, SubmapStore._read
    monkeypatch.setattr(SubmapStore, "_spill", lambda self, row: (spilled.append(row), spill(self, row))[1])
    monkeypatch.setattr(SubmapStore, "_read", lambda self, row: (reads.append(row), read(self, row))[1])
    got = run_log(log, TunnelSlamConfig())
    assert ref.loop_closure["candidates"] > 0 and len(spilled) > 10 and len(reads) >= ref.loop_closure["candidates"]
    drop = ("search_seconds", "match_seconds")
    assert {k: v for k, v in got.loop_closure.items() if k not in drop} == \
        {k: v for k, v in ref.loop_closure.items() if k not in drop}
    assert got.trajectory.poses_xyt.tobytes() == ref.trajectory.poses_xyt.tobytes()
    gc.collect()
    assert list(tmp_path.iterdir()) == []
