"""Ray queries against a triangle soup: the only module that talks to embreex.

Everything here is in world xyz. Embree's tnear is fixed at 0, so callers move ray origins off the
surface they leave with `offset` before tracing. A `QueryLog` counts the rays and seconds of the
queries made through it and can keep a sample of them, which `replay` traces again bare: the
limit a tracer's rays per second are measured against.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

# Below this many rays a second thread costs more than it saves.
_MIN_RAYS_PER_THREAD = 4096
_MISS_T = np.float32(1e37)


class RayQueryError(ValueError):
    """Ray arrays of the wrong shape or length."""


@dataclass(frozen=True, eq=False)
class Hits:
    """Closest hits of a batch of rays.

    Attributes
    ----------
    t : ndarray, float32, shape (n,)
        Ray parameter of the hit (world units when directions are unit), ``inf`` on a miss.
    prim : ndarray, int32, shape (n,)
        Index of the hit triangle in the scene's soup, -1 on a miss.
    """

    t: np.ndarray
    prim: np.ndarray


def _rays(a: np.ndarray, name: str) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float32)
    if a.ndim != 2 or a.shape[1] != 3:
        raise RayQueryError(f"{name} must be (n, 3), got shape {a.shape}")
    return a


def offset(points: np.ndarray, normals: np.ndarray, eps: float,
           directions: np.ndarray | None = None, *, axis: int = -1) -> np.ndarray:
    """Ray origins moved `eps` off their surface, to the side the rays leave towards.

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3) (or (3, n) with ``axis=0``)
        Surface points and unit normals, world xyz.
    eps : float or ndarray
        Offset distance in world units (an array broadcasts against the points: a signed
        distance per point moves it to either side).
    directions : ndarray, same shape, optional
        Ray directions; when given, each origin moves to the side of its surface that its ray
        leaves towards (two-sided surfaces), else along `normals`.
    axis : int
        The axis holding x, y, z.

    Returns
    -------
    ndarray, float32, same shape as `points`
    """
    n = np.asarray(normals, dtype=np.float32)
    if directions is None:
        return (points + np.asarray(eps, np.float32) * n).astype(np.float32, copy=False)
    cos = np.sum(np.asarray(directions) * n, axis=axis, keepdims=True)
    return (points + np.where(cos >= 0, np.float32(eps), np.float32(-eps)) * n).astype(np.float32, copy=False)


class RayScene:
    """An Embree scene over a triangle soup, answering closest-hit and occlusion queries.

    Parameters
    ----------
    triangles : ndarray, shape (m, 3, 3)
        Triangle corners in world xyz; triangle index = `prim` in `Hits`.
    threads : int
        Python threads one query is split over (Embree releases the GIL while tracing).
    robust : bool
        Embree's robust (slower, watertight-at-edges) traversal mode.
    """

    def __init__(self, triangles: np.ndarray, *, threads: int = 1, robust: bool = True):
        tri = np.ascontiguousarray(triangles, dtype=np.float32)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(tri) == 0:
            raise RayQueryError(f"triangles must be a non-empty (m, 3, 3) soup, got {tri.shape}")
        self.n_triangles = len(tri)
        self.threads = max(1, int(threads))
        self._scene = rtcore_scene.EmbreeScene(robust=robust)
        TriangleMesh(self._scene, tri)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def __getstate__(self):
        raise TypeError("an Embree scene cannot be pickled: build a RayScene in each process")

    def _split(self, n: int) -> list[slice]:
        k = min(self.threads, max(1, n // _MIN_RAYS_PER_THREAD))
        edges = np.linspace(0, n, k + 1).astype(int)
        return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]

    def _map(self, fn, n: int) -> None:
        if self._pool is None:
            fn(slice(0, n))
            return
        parts = self._split(n)
        if len(parts) == 1 or self._pool is None:
            for s in parts:
                fn(s)
        else:
            list(self._pool.map(fn, parts))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Closest hit of each ray ``origins + t * directions``, t > 0.

        Parameters
        ----------
        origins, directions : ndarray, shape (n, 3)
            World xyz; directions need not be unit (t is then in units of their length).

        Returns
        -------
        Hits
        """
        o, d = _rays(origins, "origins"), _rays(directions, "directions")
        if len(o) != len(d):
            raise RayQueryError(f"{len(o)} origins but {len(d)} directions")
        t = np.empty(len(o), np.float32)
        prim = np.empty(len(o), np.int32)

        def run(s: slice) -> None:
            out = self._scene.run(o[s], d[s], query="INTERSECT", output=True)
            t[s] = out["tfar"]
            prim[s] = out["primID"]

        self._map(run, len(o))
        t[prim < 0] = np.inf
        return Hits(t=t, prim=prim)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """Whether anything blocks each segment ``origins + t * directions``, 0 < t < tmax.

        Parameters
        ----------
        origins, directions : ndarray, shape (n, 3)
            World xyz.
        tmax : ndarray, shape (n,)
            Segment end, in units of each direction's length.

        Returns
        -------
        ndarray, bool, shape (n,)
        """
        o, d = _rays(origins, "origins"), _rays(directions, "directions")
        dist = np.array(tmax, dtype=np.float32, copy=True).reshape(-1)
        if not (len(o) == len(d) == len(dist)):
            raise RayQueryError(f"{len(o)} origins, {len(d)} directions, {len(dist)} tmax")
        blocked = np.empty(len(o), bool)

        def run(s: slice) -> None:
            blocked[s] = self._scene.run(o[s], d[s], dists=dist[s], query="OCCLUDED") == 0

        self._map(run, len(o))
        return blocked


QUERY_KINDS = ("intersect", "occluded")


@dataclass(frozen=True, eq=False)
class RecordedQuery:
    """One batch of rays sent to Embree and Embree's answer (world xyz).

    Attributes
    ----------
    kind : str
        ``"intersect"`` (closest hit) or ``"occluded"`` (segments).
    origins, directions : ndarray, float32, shape (n, 3)
    tmax : ndarray, float32, shape (n,), or None
        Segment ends in units of each direction's length (occlusion queries only).
    answer : ndarray, shape (n,)
        The hit triangle (int32, -1 on a miss) or whether the segment is blocked (bool).
    """

    kind: str
    origins: np.ndarray
    directions: np.ndarray
    tmax: np.ndarray | None
    answer: np.ndarray


@dataclass(eq=False)
class QueryLog:
    """The ray queries made through it: rays, wall seconds and this process's CPU seconds inside
    `RayScene` calls per kind, and with ``every > 0`` a copy of every `every`-th batch of each kind
    (the first included) to `replay`.

    Counting costs four clock reads per batch; keeping nothing (``every = 0``) copies nothing.
    """

    every: int = 0
    rays: dict = field(default_factory=lambda: dict.fromkeys(QUERY_KINDS, 0))
    seconds: dict = field(default_factory=lambda: dict.fromkeys(QUERY_KINDS, 0.0))
    cpu_seconds: dict = field(default_factory=lambda: dict.fromkeys(QUERY_KINDS, 0.0))
    batches: dict = field(default_factory=lambda: dict.fromkeys(QUERY_KINDS, 0))
    kept: list = field(default_factory=list)

    def intersect(self, scene: RayScene, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """`scene.intersect(origins, directions)`, counted (and kept when its turn comes)."""
        t0, c0 = time.perf_counter(), time.process_time()
        hits = scene.intersect(origins, directions)
        self._count("intersect", t0, c0, origins, directions, None, hits.prim)
        return hits

    def occluded(self, scene: RayScene, origins: np.ndarray, directions: np.ndarray,
                 tmax: np.ndarray) -> np.ndarray:
        """`scene.occluded(origins, directions, tmax)`, counted (and kept when its turn comes)."""
        t0, c0 = time.perf_counter(), time.process_time()
        blocked = scene.occluded(origins, directions, tmax)
        self._count("occluded", t0, c0, origins, directions, tmax, blocked)
        return blocked

    def _count(self, kind: str, t0: float, c0: float, origins, directions, tmax, answer: np.ndarray) -> None:
        self.seconds[kind] += time.perf_counter() - t0
        self.cpu_seconds[kind] += time.process_time() - c0
        self.rays[kind] += len(answer)
        turn = self.batches[kind]
        self.batches[kind] += 1
        if self.every and turn % self.every == 0:
            copy = lambda a: np.array(a, dtype=np.float32, copy=True)
            self.kept.append(RecordedQuery(kind, copy(origins).reshape(-1, 3), copy(directions).reshape(-1, 3),
                                           None if tmax is None else copy(tmax).reshape(-1), answer.copy()))

    def stats(self) -> dict:
        """``{kind: {"rays": int, "seconds": float, "cpu_seconds": float}}``: every query, kept or not (JSON)."""
        return {k: {"rays": int(self.rays[k]), "seconds": float(self.seconds[k]),
                    "cpu_seconds": float(self.cpu_seconds[k])} for k in QUERY_KINDS}


@dataclass(frozen=True, eq=False)
class Replayed:
    """The kept queries of one kind traced again: `rays` in `seconds` of wall time and
    `cpu_seconds` of this process's CPU time (the fastest of the repeats), and the answers in
    the order the batches were kept."""

    kind: str
    rays: int
    seconds: float
    cpu_seconds: float
    answer: np.ndarray


def replay(queries: list[RecordedQuery], scene: RayScene, *, repeat: int = 3) -> dict[str, Replayed]:
    """Trace recorded queries again through `scene`, bare: all rays of a kind in one call.

    Parameters
    ----------
    queries : list of RecordedQuery
        Batches recorded against a scene over the same triangles (`QueryLog.kept`).
    scene : RayScene
        Its `threads` split each call.
    repeat : int
        Calls per kind; the fastest is kept.

    Returns
    -------
    dict
        `Replayed` per kind present in `queries`.
    """
    out = {}
    for kind in QUERY_KINDS:
        batches = [q for q in queries if q.kind == kind]
        if not batches:
            continue
        o = np.concatenate([q.origins for q in batches])
        d = np.concatenate([q.directions for q in batches])
        if kind == "intersect":
            run = lambda: scene.intersect(o, d).prim
        else:
            tmax = np.concatenate([q.tmax for q in batches])
            run = lambda: scene.occluded(o, d, tmax)
        best = (np.inf, np.inf)
        for _ in range(max(1, repeat)):
            t0, c0 = time.perf_counter(), time.process_time()
            answer = run()
            best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
        out[kind] = Replayed(kind=kind, rays=len(o), seconds=best[0], cpu_seconds=best[1], answer=answer)
    return out
