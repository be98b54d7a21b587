"""Loop-closure search and robust acceptance over finished submaps, for any 2D front-end.

A query (the current scan ``k`` with its points in the robot frame) is matched against old, finished submaps:

1. **Candidates** come from a spatial index (``scipy.spatial.cKDTree``) over the submap anchors' current estimated
   positions, searched within ``r = clip(sigma_multiplier · σ_xy, min_search_radius_m, max_distance_m)``, where
   ``σ_xy`` is the largest positional standard deviation of the marginal covariance of pose ``k``
   (``Backend.marginal_covariance``). Submaps anchored too recently (``min_scan_gap`` scans) are skipped,
   and at most ``max_candidates`` nearest ones are tried. The tree is rebuilt only when a submap is added or a
   closure moved the estimate (``refresh``), so one query costs ``O(log S + K)`` in the number of submaps ``S``,
   not a pass over all scans.
2. **Global match**: the injected matcher (e.g. CSM with branch-and-bound, :func:`csm_global_matcher`) searches a
   wide window around the predicted relative pose (translation ``±min(r, max_window_xy_m)``, rotation
   ``±clip(sigma_multiplier · σ_θ, min_window_theta_deg, 180°)``).
3. **Acceptance**: the normalised score must reach ``min_score``, the match must not be degenerate, and its
   squared Mahalanobis distance to the current estimate, ``eᵀ (Σ_match + Σ_k) ⁻¹ e`` with
   ``e = Log(T̂_rel⁻¹ T_match)``, must stay below ``max_mahalanobis2`` (χ²₃). ``Σ_k`` (marginal of pose ``k``,
   body frame) stands in for the relative uncertainty between anchor and scan; it over-estimates it for a
   well-anchored old submap, which makes the gate permissive, so robust kernels and the final GNC pass remain
   the second and third lines of defence.
4. Accepted closures are added with :meth:`Backend.add_loop_closure` (Cauchy or Huber) and the matcher's surface
   covariance, between the query and the key ``LoopClosureConfig.attach`` names (:class:`ClosureAttach`): the
   submap's anchor, the member scan nearest to the matched pose, or the member whose points most of the query's
   points lie on at the match (``OVERLAP``). A submap's points sit where its members were estimated when they
   were inserted, so a submap bent against its anchor carries its bend into an anchor closure (3.5–4° on fhw,
   4–5° on Örebro); the member the match lies on does not. The gate of step 3 is evaluated on that key, and with
   ``OVERLAP`` the fraction of query points on that member must reach ``min_overlap`` (a match held by a few
   points of one member rests on the points of others, i.e. on their bend).
5. **Verification** (:meth:`LoopClosureDetector.verify`, called by the pipeline after its final batch pass): the residual ``rᵀ Σ_match⁻¹ r`` of every live closure at the optimised
   poses, ``r = Log(z⁻¹ · x_i⁻¹ x_j)``. The gate of step 3 judges a candidate against a prior that is loose (``Σ_k``);
   once the closure is in the graph, the robust kernel lets the rest of the graph (odometry, local matches, other
   closures) hold against a wrong one, so its residual stays large while a right one's shrinks to its own noise.
   The worst closure above ``verify_mahalanobis2`` is removed (:meth:`Backend.remove_factors`), the caller
   re-optimises, and the check repeats until none is left above the threshold: one at a time, because one wrong
   closure bends the graph and raises the residuals of right ones near it.

**Long-unclosed loops.** The marginal ``Σ_k`` grows with the drive since the last closure, but the local chain
is over-confident against a heading bias (ACES, harsh odometry: right matches 0.02 m off the corrected poses, the
estimate 1.1–1.7 m / 1.6–8° off, gate d² 23–87 > 16.27; benchmarks/results/loop_closure_carmen.md, 2026-12-18 e):

- *Widened search* (``wide_sigma_m``): when the marginal's positional sigma exceeds it, the query tries up to
  ``max_candidates · ceil(σ_xy / wide_sigma_m)`` (at most ``max_wide_candidates``) submaps within the same ``3σ``
  radius, ranked by Mahalanobis distance under the marginal's xy block rather than by distance, so a return to
  the start that drift placed metres away is still tried (Belgioioso: 3.8 m / 5° at σ_xy 2.5 m).
- *Pairwise recheck* (``recheck_sigma_scale``): a candidate that fails only gate 3 is *held* (reason ``"held"``)
  when it scores at least ``recheck_min_score`` and passes the gate with ``Σ_k`` scaled by
  ``recheck_sigma_scale²``; once held candidates of more than
  ``recheck_support`` queries (within the last ``recheck_queries``) agree pairwise (:meth:`_recheck`), the group
  is accepted together. The pairwise test compares two short chains (old pass, recent drive), where the common
  drift cancels, so it holds a right group to centimetres while a wrong match has to be repeated at the same
  offset by several queries to get in; the verification (step 5) still follows.

**Closures a loose gate cannot check** (``confirm_sigma_m``). After a long unclosed drive the marginal ``Σ_k`` is
metres wide, so gate 3 passes any match within metres of the estimate, including a perceptual alias of the old pass
whose surface is as tight as a right match's (ACES, default noise, draws 1-3: queries 242-244 to the start's
submap, 2.6-3.7 m off along the corridor, σ_match 1-3 cm, gate d² 0.8-6.4 at σ_xy 2-3 m; loop_closure_carmen.md,
2026-12-18 j). Once such a closure is in, nothing takes it back: alone on the chain since the last closure it is
satisfied exactly (residual² 0.0 after the final batch), and the right closures of later revisits are the ones that
contradict the bent graph, so the gate, the Cauchy kernel and the verification reject *them*. The gate tells an
alias at distance ``D`` from a right match only when ``D / σ_xy`` exceeds ``sqrt(max_mahalanobis2)`` ≈ 4, so when
the query's positional sigma exceeds ``confirm_sigma_m`` a candidate that passes every gate is held (reason
``"unconfirmed"``) and accepted only in a pairwise-agreeing group of held candidates of more than
``recheck_support`` queries, by the recheck's test above: a revisit is matched by several queries in a row at
the same relative pose, while an alias moves with the query (different offsets) or is found once. With
``confirm_ambiguity`` only an *ambiguous* match waits: the matcher's ``ambiguity`` (optional method of the
:class:`GlobalMatcher`; :meth:`CsmGlobalMatcher.ambiguity`) compares the best score found along the match's weakest
direction at least ``alias_min_offset_m`` away with the score at the match; a corridor alias has the right pose one
structural period away, scoring nearly as well (ACES's aliases: 0.93-1.01), while a right match in distinctive
surroundings has no such rival and is accepted at once (2026-12-18 k). It is not a perfect classifier: on held-out
rows aliases scored 0.51-0.90 (infinite-corridor) and 0.883 (ACES, harsh draw 2, accepted: 1 wrong closure, ATE 1.08 m)
while right matches reach 0.97 (2026-12-18 l). A matcher without the statistic makes every candidate wait.

The module is GTSAM-free and knows nothing of lasers or radars: a pipeline registers submaps
(:meth:`LoopClosureDetector.add_submap`) and calls :meth:`LoopClosureDetector.query`; any front-end whose scans are
``points_xy (N,2)`` in the robot frame (laser CARMEN pipeline, the tunnel radar ``shuttle`` variant) can reuse it.
"""

from __future__ import annotations

import dataclasses
import enum
import operator
import os
import tempfile
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

import numpy as np

from fgslam import se2
from fgslam._growing import Growing
from fgslam._kdtree import cKDTree
from fgslam.backend import Backend
from fgslam.errors import ConfigError, InputError
from fgslam.types import Robust, RobustKernel
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, SearchMethod, SearchWindow
from frontends.scan import Scan

__all__ = [
    "LoopClosureConfig",
    "ReachSearch",
    "ClosureAttach",
    "SubmapRef",
    "SubmapStore",
    "GlobalMatch",
    "GlobalMatcher",
    "LoopCandidate",
    "LoopClosureStats",
    "LoopClosureDetector",
    "mahalanobis2",
    "CsmLoopMatcherConfig",
    "CsmGlobalMatcher",
    "score_profile",
    "KeyframeLoopCloser",
]


class ReachSearch(enum.Enum):
    """Whether the candidate search counts a submap's reach (its farthest member from the anchor): ``OFF`` (anchor
    distance only), ``ALWAYS`` (anchor distance minus the reach), ``FALLBACK`` (the reach only for a query that has no
    candidate by anchor distance: a revisit of a long submap's far end in a sparse map, without adding candidates
    where anchors are already near)."""

    OFF = "off"
    FALLBACK = "fallback"
    ALWAYS = "always"


class ClosureAttach(enum.Enum):
    """The key a closure's factor joins the query to: ``ANCHOR`` (the submap's anchor), ``NEAREST`` (the member
    scan nearest to the matched pose), ``OVERLAP`` (the member whose points hold the most query points within
    ``overlap_radius_m`` at the match; see the module docstring)."""

    ANCHOR = "anchor"
    NEAREST = "nearest"
    OVERLAP = "overlap"


@dataclass(frozen=True)
class LoopClosureConfig:
    """Loop-closure search and acceptance (see the module docstring for what every field does)."""

    enabled: bool = True
    max_distance_m: float = 10.0
    min_search_radius_m: float = 2.0
    sigma_multiplier: float = 3.0
    min_scan_gap: int = 30
    max_candidates: int = 2
    max_window_xy_m: float = 4.0
    min_window_theta_deg: float = 20.0
    # 0.65: the two wrong closures of the tuning runs (Intel harsh, Orebro default) scored 0.58 and 0.61
    min_score: float = 0.65
    max_mahalanobis2: float = 16.27  # chi-square, 3 dof, 99.9 %
    query_distance_m: float = 1.0  # query only after the robot moved this far since the last query (0: every call)
    # a candidate submap's last scan must lie this much *further* behind the query along the path than in space
    # (0: off). On a rail every older submap is near in space; only a detour (driving away and coming back) makes
    # the travelled distance exceed the straight-line one, i.e. a revisit.
    min_travel_m: float = 0.0
    robust_kernel: RobustKernel = RobustKernel.CAUCHY
    robust_scale: float = 1.0
    final_gnc: bool = True
    # residual chi-square (3 dof) of a closure at the optimised poses above which it is taken back (0: off)
    verify_mahalanobis2: float = 25.0
    # the key a closure is attached to (ClosureAttach) and whether the candidate search counts a submap's reach
    # (farthest member; ReachSearch). Chosen on Örebro and Intel (benchmarks/results/loop_closure_carmen.md,
    # 2026-12-18 b): FALLBACK alone gave Örebro 5 wrong closures, all to the far end of a submap bent 7.5°; attached
    # by overlap they are right (≤ 0.06 m / 2.4°)
    attach: ClosureAttach = ClosureAttach.OVERLAP
    search_submap_reach: ReachSearch = ReachSearch.FALLBACK
    # with attach OVERLAP: a query point is on a member when a point of that member lies within overlap_radius_m;
    # a candidate whose attached member holds less than min_overlap of the query's points is rejected (0: off)
    overlap_radius_m: float = 0.1
    min_overlap: float = 0.0
    # second chance for a candidate the consistency gate rejected (0: off; see "Long-unclosed loops" in the module
    # docstring): it is held when it passes the gate with the marginal Σ_k scaled by recheck_sigma_scale², and
    # accepted once recheck_support held candidates of other queries (within the last recheck_queries queries)
    # agree with it and with each other to pair_xy_m / pair_theta_deg. Off here; the laser sets 3
    # (LaserSlamConfig: never worse on 22 CARMEN rows, ACES/harsh 0.660 -> 0.112 m; loop_closure_carmen.md,
    # 2026-12-18 f); the tunnel's closures keep it off (not measured there)
    recheck_sigma_scale: float = 0.0
    # a held candidate must score at least this (Örebro/harsh held 3 wrong corridor matches at 0.68-0.76)
    recheck_min_score: float = 0.8
    # long-unclosed loops (0: off): when the marginal positional sigma of the query exceeds wide_sigma_m, up to
    # max_candidates · ceil(σ_xy / wide_sigma_m) candidates (at most max_wide_candidates) are tried, nearest first
    # by Mahalanobis distance under the marginal's xy block (where the drift most likely put the revisit)
    wide_sigma_m: float = 0.0
    max_wide_candidates: int = 6
    recheck_support: int = 2
    recheck_queries: int = 10
    pair_xy_m: float = 0.2
    pair_theta_deg: float = 2.0
    # confirmation of closures the gate cannot check (0: off; see "Closures a loose gate cannot check" in the module
    # docstring): when the query's marginal positional sigma exceeds confirm_sigma_m, a candidate that passes every
    # gate is held (reason "unconfirmed") and accepted only with a group of held candidates of more than
    # recheck_support queries that agree pairwise, as the recheck's groups. Off here; the laser sets it
    # (LaserSlamConfig; loop_closure_carmen.md, 2026-12-18 j)
    confirm_sigma_m: float = 0.0
    # only ambiguous matches wait for the confirmation (0: every one waits): a candidate at a loose marginal whose
    # match is unambiguous along its weakest direction (the matcher's ``ambiguity``, the best score found at least
    # the matcher's alias_min_offset_m away along that direction over the best near the match, below
    # confirm_ambiguity) is accepted at once. Off here; the laser sets 0.9 (loop_closure_carmen.md, 2026-12-18 k)
    confirm_ambiguity: float = 0.0

    def __post_init__(self) -> None:
        if self.max_distance_m <= 0 or self.min_search_radius_m <= 0 or self.sigma_multiplier <= 0:
            raise ConfigError("loop_closure: distances and sigma_multiplier must be positive")
        if self.min_search_radius_m > self.max_distance_m:
            raise ConfigError("loop_closure: min_search_radius_m must not exceed max_distance_m")
        if self.max_candidates < 1 or self.query_distance_m < 0 or self.min_scan_gap < 0 or self.min_travel_m < 0:
            raise ConfigError("loop_closure: max_candidates >= 1, query_distance_m >= 0 and min_scan_gap >= 0 required")
        if not (0.0 <= self.min_score <= 1.0) or self.max_mahalanobis2 <= 0:
            raise ConfigError("loop_closure: min_score in [0, 1] and max_mahalanobis2 > 0 required")
        if not self.verify_mahalanobis2 >= 0:
            raise ConfigError("loop_closure: verify_mahalanobis2 >= 0 required (0 = no verification)")
        if not self.overlap_radius_m > 0:
            raise ConfigError(f"loop_closure: overlap_radius_m must be > 0, got {self.overlap_radius_m}")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ConfigError(f"loop_closure: min_overlap must be in [0, 1], got {self.min_overlap}")
        if not (self.recheck_sigma_scale == 0 or self.recheck_sigma_scale >= 1):
            raise ConfigError(f"loop_closure: recheck_sigma_scale must be 0 (off) or >= 1, "
                              f"got {self.recheck_sigma_scale}")
        if self.wide_sigma_m < 0 or self.max_wide_candidates < self.max_candidates:
            raise ConfigError(f"loop_closure: wide_sigma_m >= 0 (0: off) and max_wide_candidates >= max_candidates "
                              f"required, got {self.wide_sigma_m}, {self.max_wide_candidates}")
        if not 0.0 <= self.recheck_min_score <= 1.0:
            raise ConfigError(f"loop_closure: recheck_min_score must be in [0, 1], got {self.recheck_min_score}")
        if self.recheck_support < 1 or self.recheck_queries < 1 or not (self.pair_xy_m > 0 and self.pair_theta_deg > 0):
            raise ConfigError("loop_closure: recheck_support >= 1, recheck_queries >= 1 and positive pair tolerances "
                              "required")
        if not self.confirm_sigma_m >= 0:
            raise ConfigError(f"loop_closure: confirm_sigma_m must be >= 0 (0: off), got {self.confirm_sigma_m}")
        if not self.confirm_ambiguity >= 0:
            raise ConfigError(f"loop_closure: confirm_ambiguity must be >= 0 (0: every candidate at a loose marginal "
                              f"waits), got {self.confirm_ambiguity}")
        if self.min_overlap > 0 and self.attach is not ClosureAttach.OVERLAP:
            raise ConfigError("loop_closure: min_overlap > 0 needs attach: overlap (the overlap is measured on the "
                              "attached member)")

    @property
    def robust(self) -> Robust:
        return Robust(self.robust_kernel, self.robust_scale)


@dataclass(frozen=True)
class SubmapRef:
    """A finished submap: ``points_xy (M,2)`` in the frame of its anchor pose ``anchor``; ``last`` is the index of
    the newest scan it holds (a query must be ``min_scan_gap`` scans newer). Optionally its member scans: their
    keys ``member_keys (K,)`` and poses in the anchor frame as they were inserted, ``members_xyt (K,3)``, and for
    every point the row of its member, ``point_members (M,)`` (-1: a point of no listed member); a closure can
    then be attached to a member (:class:`ClosureAttach`), and a revisit of the submap's far end is a candidate
    (``reach_m``)."""

    id: int
    anchor: int
    last: int
    points_xy: np.ndarray
    member_keys: np.ndarray | None = None
    members_xyt: np.ndarray | None = None
    point_members: np.ndarray | None = None

    def __post_init__(self) -> None:
        n_pts = len(self.points_xy)
        if (self.member_keys is None) != (self.members_xyt is None) or (
                self.member_keys is not None and len(self.member_keys) != len(self.members_xyt)):
            raise InputError(f"submap {self.id}: member_keys and members_xyt must be given together, one row each")
        if self.point_members is not None:
            pm = np.asarray(self.point_members)
            k = 0 if self.member_keys is None else len(self.member_keys)
            if pm.shape != (n_pts,) or (n_pts and (pm.min() < -1 or pm.max() >= k)):
                raise InputError(f"submap {self.id}: point_members must be ({n_pts},) member rows in [-1, {k}), "
                                 f"got shape {pm.shape}")

    @property
    def reach_m(self) -> float:
        """Distance of the farthest member pose from the anchor (0 without members)."""
        if self.members_xyt is None or len(self.members_xyt) == 0:
            return 0.0
        return float(np.hypot(self.members_xyt[:, 0], self.members_xyt[:, 1]).max())

    def nearest_member(self, pose_xyt: np.ndarray) -> tuple[int, np.ndarray]:
        """The member key nearest to ``pose_xyt`` (anchor frame) and its pose in the anchor frame (the anchor
        itself without members)."""
        if self.members_xyt is None or len(self.members_xyt) == 0:
            return self.anchor, np.zeros(3)
        d = np.hypot(self.members_xyt[:, 0] - pose_xyt[0], self.members_xyt[:, 1] - pose_xyt[1])
        return self.member(int(np.argmin(d)))

    def member(self, row: int) -> tuple[int, np.ndarray]:
        """Key and anchor-frame pose of member ``row`` (-1 or no members: the anchor)."""
        if row < 0 or self.members_xyt is None:
            return self.anchor, np.zeros(3)
        return int(self.member_keys[row]), np.asarray(self.members_xyt[row], dtype=float)

    def overlap(self, tree: cKDTree, pose_xyt: np.ndarray, points_xy: np.ndarray, radius: float) -> tuple[int, float]:
        """The member row holding the most of ``points_xy`` (robot frame, placed at ``pose_xyt`` in the anchor
        frame) within ``radius`` of one of its points, and that fraction of the points. ``tree`` is a k-d tree over
        :attr:`points_xy`. Without ``point_members`` the whole submap counts as one member, row -1 (the anchor)."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        if len(pts) == 0 or len(self.points_xy) == 0:
            return -1, 0.0
        hits = tree.query_ball_point(se2.transform_points(pose_xyt, pts), r=radius)
        lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if lens.sum() == 0:
            return -1, 0.0
        if self.point_members is None:
            return -1, float(np.mean(lens > 0))
        near = np.asarray(self.point_members)[np.concatenate([h for h in hits if h]).astype(np.int64)]
        query = np.repeat(np.arange(len(pts)), lens)
        k = len(self.member_keys)
        own = near >= 0
        # each query point counts once per member it lies on
        pairs = np.unique(query[own] * k + near[own])
        counts = np.bincount(pairs % k, minlength=k)
        row = int(np.argmax(counts))
        return row, float(counts[row]) / len(pts)


class SubmapStore:
    """The finished submaps of a :class:`LoopClosureDetector`, in registration order: a sequence of
    :class:`SubmapRef` (``len``, ``store[i]``, iteration, ``append``) whose memory stays bounded on long runs.

    The newest ``in_memory`` submaps are kept as given; each older one is *spilled*: its arrays (``points_xy``,
    ``member_keys``, ``members_xyt``, ``point_members``) are appended to a scratch file in ``directory`` (default:
    the system's temporary folder, ``TMPDIR``), in the ``.npy`` format, and ``store[i]`` reads them back as a new
    :class:`SubmapRef` with the same dtypes, shapes and values (the ``cache`` most recently read are kept). A
    closure may return to any old place, so nothing is dropped; what the candidate search reads of *every* submap
    stays in memory, packed (``ids``, ``anchors``, ``lasts``, ``reach_m``: 32 bytes per submap), so a search never
    reads the file; only the candidates it picks are read. The file is created at the first spill and removed by
    :meth:`close`, by the context manager (also when the block raises), when a write fails, and when the store is
    garbage-collected or the interpreter exits (a killed process leaves an ``fgslam-loops-*`` file behind)."""

    def __init__(self, in_memory: int = 64, directory: str | None = None, cache: int = 8):
        if in_memory < 0 or cache < 0:
            raise ConfigError(f"SubmapStore: in_memory >= 0 and cache >= 0 required, got {in_memory}, {cache}")
        self.in_memory = int(in_memory)
        self.directory = directory
        self._cache_size = int(cache)
        self._meta = Growing((4,), np.int64)  # per submap: id, anchor, last, file offset (-1: in memory)
        self._reach = Growing(())
        self._recent: dict[int, SubmapRef] = {}  # row -> submap, the newest in_memory ones
        self._cache: OrderedDict[int, SubmapRef] = OrderedDict()  # row -> read back (LRU)
        self._file = None
        self._path: Path | None = None
        self._finalizer = None
        self._closed = False

    # -- the sequence
    def __len__(self) -> int:
        return len(self._meta)

    def __iter__(self) -> Iterator[SubmapRef]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> SubmapRef:
        i = operator.index(i)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"submap row {i} out of range ({n} submaps)")
        s = self._recent.get(i)
        if s is None:
            s = self._cache.get(i)
            if s is None:
                s = self._read(i)
                if self._cache_size:
                    self._cache[i] = s
                    while len(self._cache) > self._cache_size:
                        self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(i)
        return s

    def append(self, submap: SubmapRef) -> None:
        """Add ``submap`` as the newest; spill the oldest one held in memory when more than ``in_memory`` are."""
        if self._closed:
            raise InputError("SubmapStore: closed")
        self._recent[len(self)] = submap
        self._meta.append((submap.id, submap.anchor, submap.last, -1))
        self._reach.append(submap.reach_m)
        while len(self._recent) > self.in_memory:
            self._spill(next(iter(self._recent)))

    # -- what every search reads, in memory
    @property
    def ids(self) -> np.ndarray:
        """``(S,)`` the submaps' ids, in row order."""
        return self._meta[:, 0].copy()

    @property
    def anchors(self) -> np.ndarray:
        """``(S,)`` their anchor keys."""
        return self._meta[:, 1].copy()

    @property
    def lasts(self) -> np.ndarray:
        """``(S,)`` their newest scans (``SubmapRef.last``)."""
        return self._meta[:, 2].copy()

    @property
    def reach_m(self) -> np.ndarray:
        """``(S,)`` their ``SubmapRef.reach_m``."""
        return self._reach.array()

    @property
    def n_spilled(self) -> int:
        """Submaps held in the scratch file."""
        return int(np.count_nonzero(self._meta[:, 3] >= 0))

    @property
    def scratch(self) -> Path | None:
        """The scratch file (None before the first spill and after :meth:`close`)."""
        return self._path

    # -- the scratch file
    _FIELDS = ("points_xy", "member_keys", "members_xyt", "point_members")

    def _spill(self, row: int) -> None:
        s = self._recent[row]
        try:
            if self._file is None:
                fd, name = tempfile.mkstemp(prefix="fgslam-loops-", suffix=".npy", dir=self.directory)
                self._path = Path(name)
                self._file = os.fdopen(fd, "w+b")
                self._finalizer = weakref.finalize(self, _remove_scratch, self._file, self._path)
            fh = self._file
            fh.seek(0, os.SEEK_END)
            offset = fh.tell()
            present = np.array([getattr(s, name) is not None for name in self._FIELDS])
            np.lib.format.write_array(fh, present, allow_pickle=False)
            for name in self._FIELDS:
                value = getattr(s, name)
                if value is not None:
                    np.lib.format.write_array(fh, np.asarray(value), allow_pickle=False)
        except BaseException:
            self.close()
            raise
        self._meta[row, 3] = offset
        del self._recent[row]

    def _read(self, row: int) -> SubmapRef:
        if self._file is None:
            raise InputError("SubmapStore: closed (its spilled submaps are gone)")
        sid, anchor, last, offset = (int(v) for v in self._meta[row])
        fh = self._file
        fh.seek(offset)
        present = np.lib.format.read_array(fh, allow_pickle=False)
        arrays = {name: np.lib.format.read_array(fh, allow_pickle=False) if there else None
                  for name, there in zip(self._FIELDS, present.tolist())}
        return SubmapRef(sid, anchor, last, **arrays)

    def close(self) -> None:
        """Remove the scratch file (spilled submaps can no longer be read; the store takes no more submaps)."""
        self._closed = True
        if self._finalizer is not None:
            self._finalizer()
        self._file = self._path = None
        self._cache.clear()

    def __enter__(self) -> "SubmapStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _remove_scratch(fh, path: Path) -> None:
    fh.close()
    path.unlink(missing_ok=True)


@dataclass(frozen=True)
class GlobalMatch:
    """Result of a global match of a scan against a submap: the scan's pose in the anchor frame
    ``pose_xyt (3,)``, its covariance ``cov_xyt (3,3)`` (factor tangent), a normalised ``score`` in [0, 1] and
    whether the surface was degenerate (probability mass on the window border)."""

    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    score: float
    degenerate: bool = False


class GlobalMatcher(Protocol):
    """A global matcher; it may also offer ``ambiguity(submap, points_xy, match, half_length_m) -> float`` (see
    :meth:`CsmGlobalMatcher.ambiguity`), read with ``confirm_ambiguity``."""

    def __call__(
        self, submap: SubmapRef, points_xy: np.ndarray, guess_xyt: np.ndarray, window_xy: float, window_theta: float
    ) -> GlobalMatch | None: ...


@dataclass(frozen=True)
class LoopCandidate:
    """One tried closure (accepted or not), kept for the report and for precision measurements. ``anchor`` is the
    key the closure is attached to (the submap member nearest to the match, see :class:`SubmapRef`) and
    ``measured_xyt`` the query's pose in that key's frame. ``factor_id`` is
    the backend factor of an accepted closure (-1 otherwise); ``residual2`` the residual chi-square at which
    :meth:`LoopClosureDetector.verify` took it back (reason ``"verification"``), NaN otherwise; ``overlap`` the
    fraction of the query's points on the attached member (``ClosureAttach.OVERLAP``), NaN otherwise; ``ambiguity``
    the matcher's ambiguity statistic when ``confirm_ambiguity`` judged it (:meth:`CsmGlobalMatcher.ambiguity`),
    NaN otherwise."""

    query: int
    anchor: int
    submap: int
    measured_xyt: np.ndarray | None
    cov_xyt: np.ndarray | None
    score: float
    mahalanobis2: float
    accepted: bool
    reason: str
    factor_id: int = -1
    residual2: float = float("nan")
    overlap: float = float("nan")
    ambiguity: float = float("nan")


@dataclass
class LoopClosureStats:
    queries: int = 0
    candidates: int = 0
    matched: int = 0
    accepted: int = 0
    rejected_score: int = 0
    rejected_degenerate: int = 0
    rejected_consistency: int = 0
    rejected_overlap: int = 0
    rejected_no_match: int = 0
    removed_verification: int = 0  # accepted first, taken back by verify() (no longer counted in ``accepted``)
    wide_queries: int = 0  # queries with the widened candidate set (wide_sigma_m)
    accepted_recheck: int = 0  # of ``accepted``: held after the consistency gate, accepted by pairwise agreement
    rejected_unconfirmed: int = 0  # passed every gate at a loose marginal (confirm_sigma_m), never confirmed (yet)
    accepted_confirmed: int = 0  # of ``accepted``: held as unconfirmed, accepted by pairwise agreement
    accepted_unambiguous: int = 0  # of ``accepted``: at a loose marginal, accepted at once as unambiguous
    search_seconds: float = 0.0
    match_seconds: float = 0.0
    tree_rebuilds: int = 0

    @property
    def rejected(self) -> int:
        return (self.rejected_score + self.rejected_degenerate + self.rejected_consistency + self.rejected_overlap
                + self.rejected_no_match + self.removed_verification + self.rejected_unconfirmed)

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items()}
        out["rejected"] = self.rejected
        return out


_HELD = ("held", "unconfirmed")  # candidates kept for a pairwise group (_recheck)


def mahalanobis2(predicted_xyt: np.ndarray, measured_xyt: np.ndarray, cov_xyt: np.ndarray) -> float:
    """``eᵀ Σ⁻¹ e`` with ``e = Log(predicted⁻¹ · measured)`` (tangent of the predicted relative pose)."""
    e = se2.log(se2.between(np.asarray(predicted_xyt, float), np.asarray(measured_xyt, float)))
    return float(e @ np.linalg.solve(cov_xyt, e))


@dataclass
class LoopClosureDetector:
    """Stateful loop-closure search over the submaps registered so far (see the module docstring)."""

    config: LoopClosureConfig
    matcher: GlobalMatcher
    submaps: SubmapStore = field(default_factory=SubmapStore)  # old ones spilled to disk (SubmapStore)
    candidates: list[LoopCandidate] = field(default_factory=list)
    stats: LoopClosureStats = field(default_factory=LoopClosureStats)
    _tree: cKDTree | None = None
    _tree_ids: np.ndarray | None = None
    _reach: np.ndarray | None = None
    _dirty: bool = True
    _anchor_xy: dict[int, np.ndarray] = field(default_factory=dict)
    _last_query_xy: np.ndarray | None = None
    _point_trees: OrderedDict = field(default_factory=OrderedDict)  # submap id -> cKDTree over its points (LRU)
    _held: list = field(default_factory=list)  # (query number, position in candidates) of held candidates

    def add_submap(self, submap: SubmapRef, anchor_xy: np.ndarray) -> None:
        """Register a finished submap whose anchor is currently estimated at ``anchor_xy (2,)``."""
        self.submaps.append(submap)
        self._anchor_xy[submap.id] = np.asarray(anchor_xy, dtype=float).reshape(2)
        self._dirty = True

    def refresh(self, anchor_position: Callable[[int], np.ndarray]) -> None:
        """Re-read every anchor's position (call after the estimate moved, e.g. after accepted closures)."""
        for sid, anchor in zip(self.submaps.ids.tolist(), self.submaps.anchors.tolist()):
            self._anchor_xy[sid] = np.asarray(anchor_position(anchor), dtype=float)[:2]
        self._dirty = True

    def candidate_submaps(
        self, k: int, position_xy: np.ndarray, radius: float, travelled: Callable[[int], float] | None = None,
        count: int = 0, cov_xy: np.ndarray | None = None,
    ) -> list[SubmapRef]:
        """Finished submaps within ``radius`` of ``position_xy`` (by anchor distance, or, per
        ``LoopClosureConfig.search_submap_reach``, anchor distance minus the submap's ``reach_m``), old enough for
        scan ``k`` (and, with ``min_travel_m`` and ``travelled(scan) -> metres along the path``, reached again after
        a detour of at least ``min_travel_m``), nearest first, at most ``count`` (0: ``max_candidates``). With
        ``cov_xy (2,2)`` the anchor-distance search ranks by Mahalanobis distance under it instead."""
        if not self.submaps:
            return []
        if self._dirty or self._tree is None:
            self._tree_ids = self.submaps.ids
            self._tree = cKDTree(np.array([self._anchor_xy[sid] for sid in self._tree_ids.tolist()]))
            self._reach = self.submaps.reach_m
            self._dirty = False
            self.stats.tree_rebuilds += 1
        mode = self.config.search_submap_reach
        xy = np.asarray(position_xy, float)[:2]
        extra = 0.0 if mode is ReachSearch.OFF else float(self._reach.max())
        hits = self._tree.query_ball_point(xy, r=radius + extra)
        if not hits:
            return []
        hits = np.asarray(hits)
        d_anchor = np.linalg.norm(self._tree.data[hits] - xy, axis=1)
        count = count or self.config.max_candidates
        if mode is not ReachSearch.ALWAYS:
            rank = None
            if cov_xy is not None:
                delta = self._tree.data[hits] - xy
                rank = np.einsum("ni,ni->n", delta, np.linalg.solve(cov_xy, delta.T).T)
            out = self._pick(k, hits, d_anchor, radius, travelled, count, rank)
            if out or mode is ReachSearch.OFF:
                return out
        return self._pick(k, hits, np.maximum(d_anchor - self._reach[hits], 0.0), radius, travelled, count)

    def _pick(self, k: int, hits: np.ndarray, d: np.ndarray, radius: float,
              travelled: Callable[[int], float] | None, count: int, rank: np.ndarray | None = None) -> list[SubmapRef]:
        """The submaps ``hits`` at distances ``d`` within ``radius``, old and far back enough, nearest first (by
        ``rank`` when given, else by ``d``), at most ``count``."""
        keep = d <= radius
        hits, d = hits[keep], d[keep]
        rank = d if rank is None else rank[keep]
        out = []
        order = np.argsort(rank, kind="stable")
        for h, dist in zip(hits[order], d[order]):
            s = self.submaps[int(h)]
            far_back = (
                self.config.min_travel_m <= 0
                or travelled is None
                or travelled(k) - travelled(s.last) - dist >= self.config.min_travel_m
            )
            if k - s.last >= self.config.min_scan_gap and far_back:
                out.append(s)
                if len(out) == count:
                    break
        return out

    def query(
        self, backend: Backend, k: int, points_xy: np.ndarray, travelled: Callable[[int], float] | None = None
    ) -> list[LoopCandidate]:
        """Search closures for scan ``k`` (already in ``backend``) and add the accepted ones. Returns the tried
        candidates. The caller runs ``backend.update()`` (and :meth:`refresh`) when something was accepted.
        ``travelled(scan)`` (metres along the path) enables the ``min_travel_m`` revisit filter."""
        cfg = self.config
        if not cfg.enabled or not self.submaps:
            return []
        t0 = time.perf_counter()
        pose_k = backend.pose(k)
        if self._last_query_xy is not None and np.hypot(*(pose_k[:2] - self._last_query_xy)) < cfg.query_distance_m:
            return []
        self._last_query_xy = pose_k[:2].copy()
        self.stats.queries += 1
        cov_k = backend.marginal_covariance(k)
        sigma_xy = float(np.sqrt(max(np.linalg.eigvalsh(cov_k[:2, :2]).max(), 0.0)))
        sigma_t = float(np.sqrt(max(cov_k[2, 2], 0.0)))
        radius = float(np.clip(cfg.sigma_multiplier * sigma_xy, cfg.min_search_radius_m, cfg.max_distance_m))
        window_xy = min(radius, cfg.max_window_xy_m)
        window_t = float(np.clip(cfg.sigma_multiplier * sigma_t, np.deg2rad(cfg.min_window_theta_deg), np.pi))
        count, cov_xy = cfg.max_candidates, None
        if cfg.wide_sigma_m > 0 and sigma_xy > cfg.wide_sigma_m:  # a long-unclosed loop: search where it drifted
            count = min(cfg.max_wide_candidates, cfg.max_candidates * int(np.ceil(sigma_xy / cfg.wide_sigma_m)))
            rot = se2.rotation(pose_k[2])
            cov_xy = rot @ cov_k[:2, :2] @ rot.T  # the marginal is in the body frame, the anchors in the world's
            self.stats.wide_queries += 1
        cands = self.candidate_submaps(k, pose_k[:2], radius, travelled, count, cov_xy)
        self.stats.search_seconds += time.perf_counter() - t0
        tried = []
        for s in cands:
            self.stats.candidates += 1
            guess = se2.between(backend.pose(s.anchor), pose_k)
            t1 = time.perf_counter()
            m = self.matcher(s, points_xy, guess, window_xy, window_t)
            self.stats.match_seconds += time.perf_counter() - t1
            tried.append(self._judge(backend, k, s, cov_k, m, points_xy, sigma_xy, window_xy))
        start = len(self.candidates)
        self.candidates.extend(tried)
        if cfg.recheck_sigma_scale > 0 or cfg.confirm_sigma_m > 0:
            n = self.stats.queries
            self._held = [h for h in self._held if n - h[0] < cfg.recheck_queries]
            self._held += [(n, start + i) for i, c in enumerate(tried) if c.reason in _HELD]
            if any(c.reason in _HELD for c in tried):
                self._recheck(backend)
        return tried

    def _recheck(self, backend: Backend) -> None:
        """Accept the newest held candidates that ``recheck_support`` held candidates of other queries agree with
        pairwise (and the group with them): two closures ``a``, ``b`` agree when the query-to-query motion they imply,
        ``z_a⁻¹ · (x_key_a⁻¹ x_key_b) · z_b``, matches the estimate's ``x_query_a⁻¹ x_query_b`` within
        ``pair_xy_m`` / ``pair_theta_deg``. Both sides are short chains (the old pass, the recent drive), so the
        common drift that made the gate reject them cancels; a single wrong match does not, and neither do
        wrong matches of different offsets."""
        cfg = self.config
        cands = [self.candidates[i] for _, i in self._held]
        if len({c.query for c in cands}) <= cfg.recheck_support:
            return
        x = {key: backend.pose(key) for c in cands for key in (c.query, c.anchor)}

        def agree(a: LoopCandidate, b: LoopCandidate) -> bool:
            if a.query == b.query:
                return False
            implied = se2.compose(se2.between(a.measured_xyt, se2.between(x[a.anchor], x[b.anchor])), b.measured_xyt)
            e = se2.between(se2.between(x[a.query], x[b.query]), implied)
            return bool(np.hypot(e[0], e[1]) <= cfg.pair_xy_m and abs(e[2]) <= np.deg2rad(cfg.pair_theta_deg))

        newest = max(c.query for c in cands)
        for n, c in enumerate(cands):
            if c.query != newest:
                continue
            group = [n]  # greedy clique: every member agrees with every other
            for m in range(len(cands)):
                if m != n and all(agree(cands[m], cands[g]) for g in group):
                    group.append(m)
            if len({cands[g].query for g in group}) > cfg.recheck_support:
                for g in group:
                    pos = self._held[g][1]
                    h = self.candidates[pos]
                    fid = backend.add_loop_closure(h.anchor, h.query, h.measured_xyt, h.cov_xyt, robust=cfg.robust)
                    self.candidates[pos] = dataclasses.replace(h, accepted=True, reason="accepted", factor_id=fid)
                    self.stats.accepted += 1
                    if h.reason == "held":
                        self.stats.accepted_recheck += 1
                        self.stats.rejected_consistency -= 1
                    else:
                        self.stats.accepted_confirmed += 1
                        self.stats.rejected_unconfirmed -= 1
                self._held = []
                return

    def _judge(
        self, backend: Backend, k: int, s: SubmapRef, cov_k: np.ndarray, m: GlobalMatch | None, points_xy: np.ndarray,
        sigma_xy: float, window_xy: float = 0.0,
    ) -> LoopCandidate:
        cfg = self.config
        if m is None:
            self.stats.rejected_no_match += 1
            return LoopCandidate(k, s.anchor, s.id, None, None, 0.0, np.inf, False, "no match")
        self.stats.matched += 1
        # The submap's points are placed at the members' poses as estimated when they were inserted, so a submap
        # whose members bent against the anchor (fhw/harsh: 3.8° over 8 scans; Örebro: 4–7.5° over 11) gives a
        # match that is right relative to the member whose points it lies on and off by that bend relative to the
        # anchor. The measurement re-expressed in the member's frame is between(member, z); its right-tangent
        # covariance is the same.
        overlap = ambiguity = float("nan")
        if cfg.attach is ClosureAttach.OVERLAP:
            row, overlap = s.overlap(self._point_tree(s), m.pose_xyt, points_xy, cfg.overlap_radius_m)
            key, member = s.member(row)
        elif cfg.attach is ClosureAttach.NEAREST:
            key, member = s.nearest_member(m.pose_xyt)
        else:
            key, member = s.anchor, np.zeros(3)
        z = se2.between(member, m.pose_xyt)
        guess = se2.between(backend.pose(key), backend.pose(k))
        d2 = mahalanobis2(guess, z, m.cov_xyt + cov_k)
        reason = "accepted"
        if m.score < cfg.min_score:
            reason = "score"
            self.stats.rejected_score += 1
        elif m.degenerate:
            reason = "degenerate"
            self.stats.rejected_degenerate += 1
        elif not d2 <= cfg.max_mahalanobis2:
            reason = "consistency"
            self.stats.rejected_consistency += 1
            if cfg.recheck_sigma_scale > 0 and m.score >= cfg.recheck_min_score and not overlap < cfg.min_overlap \
                    and mahalanobis2(
                    guess, z, m.cov_xyt + cfg.recheck_sigma_scale**2 * cov_k) <= cfg.max_mahalanobis2:
                reason = "held"  # counted as a consistency rejection until _recheck accepts it
        elif overlap < cfg.min_overlap:  # NaN (attach not OVERLAP) never rejects: min_overlap is 0 there
            reason = "overlap"
            self.stats.rejected_overlap += 1
        elif cfg.confirm_sigma_m > 0 and sigma_xy > cfg.confirm_sigma_m:
            ambiguity = self._ambiguity(s, points_xy, m, window_xy)
            if ambiguity < cfg.confirm_ambiguity:  # NaN (no statistic) waits
                self.stats.accepted_unambiguous += 1
            else:
                reason = "unconfirmed"  # counted as rejected until _recheck accepts it with a group
                self.stats.rejected_unconfirmed += 1
        accepted = reason == "accepted"
        fid = -1
        if accepted:
            fid = backend.add_loop_closure(key, k, z, m.cov_xyt, robust=cfg.robust)
            self.stats.accepted += 1
        return LoopCandidate(k, key, s.id, z, m.cov_xyt, m.score, d2, accepted, reason, fid, overlap=overlap,
                             ambiguity=ambiguity)

    def _ambiguity(self, s: SubmapRef, points_xy: np.ndarray, m: GlobalMatch, window_xy: float) -> float:
        """The matcher's ambiguity of ``m`` over ``window_xy`` (NaN when the rule is off or the matcher has none)."""
        measure = getattr(self.matcher, "ambiguity", None)
        if not self.config.confirm_ambiguity > 0 or measure is None:
            return float("nan")
        return float(measure(s, points_xy, m, window_xy))

    def _point_tree(self, s: SubmapRef) -> cKDTree:
        """k-d tree over the points of ``s`` (the last 64 submaps kept)."""
        tree = self._point_trees.get(s.id)
        if tree is None:
            tree = cKDTree(np.asarray(s.points_xy, dtype=float).reshape(-1, 2))
            self._point_trees[s.id] = tree
            while len(self._point_trees) > 64:
                self._point_trees.popitem(last=False)
        else:
            self._point_trees.move_to_end(s.id)
        return tree

    def accepted(self) -> list[LoopCandidate]:
        return [c for c in self.candidates if c.accepted]

    def residuals2(self, poses_xyt: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions in :attr:`candidates` of the live (accepted) closures and their residual chi-square
        ``rᵀ Σ⁻¹ r``, ``r = Log(z⁻¹ · x_anchor⁻¹ x_query)``, at ``poses_xyt (N,3)`` whose pose indices are
        ``indices (N,)`` (:attr:`Backend.indices`)."""
        live = [n for n, c in enumerate(self.candidates) if c.accepted]
        if not live:
            return np.zeros(0, dtype=int), np.zeros(0)
        poses = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
        row = {int(k): n for n, k in enumerate(np.asarray(indices).reshape(-1))}
        cands = [self.candidates[n] for n in live]
        xa = poses[[row[c.anchor] for c in cands]]
        xq = poses[[row[c.query] for c in cands]]
        z = np.array([c.measured_xyt for c in cands])
        r = se2.log(se2.between(z, se2.between(xa, xq)))
        cov = np.array([c.cov_xyt for c in cands])
        d2 = np.einsum("ni,ni->n", r, np.linalg.solve(cov, r[:, :, None])[:, :, 0])
        return np.asarray(live), d2

    def verify(self, backend: Backend, poses_xyt: np.ndarray | None = None) -> LoopCandidate | None:
        """Take back the live closure with the largest residual chi-square at ``poses_xyt`` (default: the
        backend's current estimate) when it exceeds ``verify_mahalanobis2``: its factor is removed from ``backend``
        (the caller updates / re-optimises and calls again until this returns None). Returns the removed closure."""
        limit = self.config.verify_mahalanobis2
        if limit <= 0:
            return None
        poses = backend.estimate() if poses_xyt is None else poses_xyt
        live, d2 = self.residuals2(poses, backend.indices)
        if len(live) == 0 or not d2.max() > limit:
            return None
        worst = int(np.argmax(d2))
        n = int(live[worst])
        c = self.candidates[n]
        backend.remove_factors([c.factor_id])
        self.candidates[n] = dataclasses.replace(c, accepted=False, reason="verification", residual2=float(d2[worst]))
        self.stats.accepted -= 1
        self.stats.removed_verification += 1
        return self.candidates[n]


@dataclass(frozen=True)
class CsmLoopMatcherConfig:
    """The CSM matcher used for closures, in two stages on the same submap table: a branch-and-bound search of
    the wide window with a coarse angular step (``wide_angular_step_deg``, on points thinned to ``wide_voxel_m``),
    then a local search (``refine_window_xy_m`` / ``refine_window_theta_deg``, the matcher's own angular step)
    around the wide optimum, whose surface gives the score and the self-calibrated covariance, times ``covariance_scale`` (1 by
    default: the laser pipeline uses it unscaled, measured in ``benchmarks/results/loop_closure_carmen.md``; the
    tunnel radar pipeline still sets its own); a wide optimum whose normalised score is below ``min_wide_score`` is
    returned unrefined with the wide stage's surface; ``cache_size`` submap tables are kept. (A coarser *table* is not faster: its branch-and-bound bounds get loose.)"""

    # the 3-point line test, as the laser's local matching (fgslam/slam/laser.py LaserFrontendConfig.table)
    table: LookupTableConfig = field(default_factory=lambda: LookupTableConfig(resolution=0.05, sigma=0.07,
                                                                               line_min_points=3))
    wide_angular_step_deg: float = 0.5
    wide_voxel_m: float = 0.1
    refine_window_xy_m: float = 0.3
    refine_window_theta_deg: float = 3.0
    covariance_scale: float = 1.0
    cache_size: int = 64
    method: SearchMethod = SearchMethod.BRANCH_AND_BOUND
    # the ambiguity statistic (CsmGlobalMatcher.ambiguity, LoopClosureConfig.confirm_ambiguity): the score profile
    # along the match's weakest direction, sampled every alias_step_m, each sample the best over ±alias_across_m
    # across (alias_step_m steps) and ±alias_theta_deg (alias_theta_step_deg steps); samples at least
    # alias_min_offset_m from the match count as "elsewhere" (ACES's corridor aliases: 2.6-4.7 m)
    alias_step_m: float = 0.05
    alias_across_m: float = 0.3
    alias_theta_deg: float = 1.5
    alias_theta_step_deg: float = 0.5
    alias_min_offset_m: float = 0.5
    # a wide optimum scoring below this is returned unrefined (it cannot reach min_score 0.65 in a ±0.3 m / ±3°
    # refinement): the refinement's self-calibration re-rasterises the whole submap at the wide residual scale of a
    # bad match, which made one query cost up to a minute (loaded) on edmonton and infinite-corridor (py-spy: all in
    # LookupTable.rescaled)
    min_wide_score: float = 0.4

    def __post_init__(self) -> None:
        if not self.covariance_scale > 0 or self.cache_size < 1:
            raise ConfigError("loop matcher: covariance_scale > 0 and cache_size >= 1 required")
        if self.wide_angular_step_deg <= 0 or self.wide_voxel_m < 0:
            raise ConfigError("loop matcher: wide_angular_step_deg > 0 and wide_voxel_m >= 0 required")
        if self.refine_window_xy_m <= 0 or self.refine_window_theta_deg <= 0:
            raise ConfigError("loop matcher: the refinement window must be positive")
        if not 0.0 <= self.min_wide_score <= 1.0:
            raise ConfigError("loop matcher: min_wide_score in [0, 1] required")
        if not (self.alias_step_m > 0 and self.alias_across_m >= 0 and self.alias_theta_deg >= 0
                and self.alias_theta_step_deg > 0 and self.alias_min_offset_m > 0):
            raise ConfigError("loop matcher: alias_step_m, alias_theta_step_deg, alias_min_offset_m > 0 and "
                              "alias_across_m, alias_theta_deg >= 0 required")


class CsmGlobalMatcher:
    """:class:`GlobalMatcher` on :class:`frontends.csm.CorrelativeScanMatcher` (branch-and-bound by default).

    The normalised score is ``1 − mean_score / floor`` (1 = every point on a reference point, 0 = every point at
    the table's floor); a match is degenerate when the surface mass reaches the window border on any axis.
    """

    def __init__(self, matcher: CorrelativeScanMatcher, config: CsmLoopMatcherConfig | None = None):
        self.matcher = matcher
        self.config = config or CsmLoopMatcherConfig()
        # the wide stage only locates the peak: no self-calibration (the local stage calibrates)
        wide_cfg = dataclasses.replace(matcher.config, angular_step=float(np.deg2rad(self.config.wide_angular_step_deg)),
                                       self_calibrate=False)
        self._wide = CorrelativeScanMatcher(wide_cfg)
        self._tables: OrderedDict[int, LookupTable] = OrderedDict()

    def table(self, submap: SubmapRef) -> LookupTable:
        tab = self._tables.get(submap.id)
        if tab is None:
            tab = LookupTable.from_points(submap.points_xy, self.config.table)
            self._tables[submap.id] = tab
            while len(self._tables) > self.config.cache_size:
                self._tables.popitem(last=False)
        else:
            self._tables.move_to_end(submap.id)
        return tab

    def __call__(
        self, submap: SubmapRef, points_xy: np.ndarray, guess_xyt: np.ndarray, window_xy: float, window_theta: float
    ) -> GlobalMatch | None:
        cfg = self.config
        thin = _thin(points_xy, cfg.wide_voxel_m)
        if len(thin) < 2:
            return None
        table = self.table(submap)
        wide = SearchWindow(window_xy, window_xy, min(window_theta, np.pi - 1e-6))
        coarse = self._wide.match(Scan(thin), table, guess_xyt, window=wide, method=cfg.method)
        wide_score = float(np.clip(1.0 - coarse.mean_score / self.config.table.floor, 0.0, 1.0))
        if wide_score < cfg.min_wide_score:
            return GlobalMatch(np.asarray(coarse.best_pose), np.asarray(coarse.covariance), wide_score,
                               bool(np.any(coarse.degenerate)))
        local = SearchWindow(cfg.refine_window_xy_m, cfg.refine_window_xy_m, np.deg2rad(cfg.refine_window_theta_deg))
        r = self.matcher.match(Scan(points_xy), table, coarse.best_pose, window=local, method=cfg.method)
        score = float(np.clip(1.0 - r.mean_score / self.config.table.floor, 0.0, 1.0))
        cov = self.config.covariance_scale * np.asarray(r.covariance)
        return GlobalMatch(np.asarray(r.pose), cov, score, bool(np.any(r.degenerate)))

    def ambiguity(self, submap: SubmapRef, points_xy: np.ndarray, match: GlobalMatch, half_length_m: float) -> float:
        """How much the match has a rival along its weakest direction: the best score of the points (thinned as for
        the wide stage) at least ``alias_min_offset_m`` and at most ``half_length_m`` away from ``match.pose_xyt``
        along the major axis of the xy block of ``match.cov_xyt``, over the best within ``alias_min_offset_m / 2``
        (:func:`score_profile`). A corridor alias sits one structural period from the right pose along the
        corridor, where the right pose scores nearly as well: ≥ 0.93 on ACES's four aliases, 0.51-0.83 on right
        matches there (loop_closure_carmen.md, 2026-12-18 k). NaN when there is nothing beyond the offset."""
        cfg = self.config
        thin = _thin(points_xy, cfg.wide_voxel_m)
        pose = np.asarray(match.pose_xyt, dtype=float)
        rot = se2.rotation(pose[2])  # the covariance is in the matched pose's body frame, the profile in the table's
        _, vec = np.linalg.eigh(rot @ np.asarray(match.cov_xyt)[:2, :2] @ rot.T)
        t, score = score_profile(self.table(submap), thin, pose, vec[:, 1], max(half_length_m, cfg.alias_min_offset_m),
                                 cfg.alias_step_m, cfg.alias_across_m, np.deg2rad(cfg.alias_theta_deg),
                                 np.deg2rad(cfg.alias_theta_step_deg))
        far = np.abs(t) >= cfg.alias_min_offset_m - 1e-9
        near = np.abs(t) <= cfg.alias_min_offset_m / 2
        if not far.any() or not score[near].max() > 0:
            return float("nan")
        return float(score[far].max() / score[near].max())


def score_profile(table: LookupTable, points_xy: np.ndarray, pose_xyt: np.ndarray, direction_xy: np.ndarray,
                  half_length_m: float, step_m: float, across_m: float = 0.0, theta: float = 0.0,
                  theta_step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Normalised score ``1 − mean log-likelihood / floor`` of ``points_xy (N,2)`` (robot frame) placed at
    ``pose_xyt`` moved by ``t · direction_xy`` (table frame, unit) for ``t`` in ``[-half_length_m, half_length_m]``
    every ``step_m``; each sample is the best over the offsets ``±across_m`` perpendicular to it (``step_m``
    steps) and the headings ``±theta`` (``theta_step`` steps, rad). Returns ``t (T,)`` and the scores ``(T,)``."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    u = np.asarray(direction_xy, dtype=float).reshape(2)
    u = u / np.linalg.norm(u)
    t = np.arange(-half_length_m, half_length_m + 1e-9, step_m)
    a = np.arange(-across_m, across_m + 1e-9, step_m)
    shift = pose_xyt[:2] + t[:, None, None] * u + a[None, :, None] * np.array([-u[1], u[0]])  # (T, A, 2)
    best = np.full(len(t), -np.inf)
    for d in np.arange(-theta, theta + 1e-9, theta_step):
        c, s_ = np.cos(pose_xyt[2] + d), np.sin(pose_xyt[2] + d)
        rotated = pts @ np.array([[c, s_], [-s_, c]])
        v = table.lookup((shift[:, :, None, :] + rotated).reshape(-1, 2)).reshape(len(t), len(a), len(pts))
        best = np.maximum(best, v.mean(axis=2).max(axis=1))
    return t, 1.0 - best / table.floor


def _thin(points_xy: np.ndarray, voxel: float) -> np.ndarray:
    """The first point per ``voxel`` cell (all points when ``voxel`` is 0)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    if voxel <= 0 or len(pts) == 0:
        return pts
    _, first = np.unique(np.floor(pts / voxel).astype(np.int64), axis=0, return_index=True)
    return pts[np.sort(first)]


class KeyframeLoopCloser:
    """Loop closure for a pipeline that has no submaps of its own (e.g. the tunnel radar pipeline's
    ``extra_factors(backend, k, scan_view)`` hook): call ``step(backend, k, points_xy)`` once per scan, after pose
    ``k`` is in the backend. Every ``submap_scans`` scans the collected points become a finished submap in the
    frame of its first scan (poses from the backend's current estimate), then scan ``k`` is queried. Returns the
    tried candidates; the caller updates the backend when one was accepted."""

    def __init__(self, detector: LoopClosureDetector, submap_scans: int = 20):
        if submap_scans < 1:
            raise ConfigError("submap_scans must be >= 1")
        self.detector = detector
        self.submap_scans = submap_scans
        self._buffer: list[tuple[int, np.ndarray]] = []

    def step(self, backend: Backend, k: int, points_xy: np.ndarray) -> list[LoopCandidate]:
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        self._buffer.append((int(k), pts))
        if len(self._buffer) >= self.submap_scans:
            anchor = self._buffer[0][0]
            a = backend.pose(anchor)
            merged = np.concatenate([se2.transform_points(se2.between(a, backend.pose(j)), p) for j, p in self._buffer])
            if len(merged):
                sid = len(self.detector.submaps)
                self.detector.add_submap(SubmapRef(sid, anchor, int(k), merged), a[:2])
            self._buffer = []
        before = self.detector.stats.accepted  # a held candidate of an earlier query may be accepted now too
        tried = self.detector.query(backend, int(k), pts) if len(pts) >= 2 else []
        if self.detector.stats.accepted > before:
            backend.update()
            self.detector.refresh(backend.pose)
        return tried
