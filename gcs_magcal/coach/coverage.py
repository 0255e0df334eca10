"""Sphere coverage: which directions of the field the samples have seen.

The sphere of field directions is cut into ArduPilot's 80-section geodesic grid
(AP_Math/AP_GeodesicGrid): the 20 faces of the icosahedron with vertices (±g, ±1, 0),
(0, ±g, ±1), (±1, 0, ±g) (g the golden ratio), faces 10..19 the negation of faces 0..9, each
face (a, b, c) split by its edge midpoints ma = (a+b)/2, mb = (b+c)/2, mc = (c+a)/2 into four:
sub 0 = (ma, mb, mc), 1 = (a, ma, mc), 2 = (ma, b, mb), 3 = (mc, mb, c); section = 4·face + sub.
A ray v crosses face (a, b, c) iff its coefficients in the basis (a, b, c) are all ≥ 0 (the
identity in AP_GeodesicGrid.cpp's header comment); the sub-triangle follows from the signs of
its coefficients in the basis (ma, mb, mc): x < 0 → 3, else y < 0 → 1, else z < 0 → 2, else 0
(the order ``_subtriangle_index`` tests them). The 80-bit mask is laid out as
MAG_CAL_PROGRESS.completion_mask: bit ``section % 8`` of byte ``section // 8``, so a mask
compares bit for bit with the firmware's (rays exactly on an edge may fall on either side).

A finer display grid splits every section once more the same way (320 cells, nested in the
sections), for drawing the sphere.

Directions are those of the corrected sample, A (raw − b) / |A (raw − b)|, with the current
calibration estimate; :meth:`CoverageMap.recentre` recomputes every kept sample's section when
the estimate moves (as the onboard calibrator recomputes its mask after each fit step), so early
samples are neither wasted nor counted twice.

Thinning follows the onboard calibrators: a sample adds nothing to coverage when it lies closer
than an angle θ to one already kept (ArduPilot CompassCalibrator ``accept_sample``: chord
R·2 sin(θ/2) with θ ≈ 6.3°). The angle is measured as the corrected chord |A (x − y)| / R,
which does not depend on the offset estimate b, so a wrong early centre cannot thin wrongly; R
is the field strength of the current estimate (20 µT, ArduPilot's 200 mG start, before any fit,
so that early thinning errs on the side of keeping).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration

NUM_SECTIONS = 80
NUM_DISPLAY_CELLS = 320
MASK_BYTES = NUM_SECTIONS // 8

# ArduPilot CompassCalibrator: θ = ½·acos(cos A / (1 − cos A)), A = 4π/(3F) + π/3, F = 596.
_F = 2 * 300 - 4
_A = 4 * math.pi / (3 * _F) + math.pi / 3
DEFAULT_MIN_ANGLE_DEG = math.degrees(0.5 * math.acos(math.cos(_A) / (1 - math.cos(_A))))
INITIAL_RADIUS_UT = 20.0
_BLOCK = 256  # samples offered at once by extend
_OFFER_BATCH = 1 << 14  # samples offer queues before judging them
_PAIRS_BLOCK = 1 << 16  # sample-to-kept distances computed at once
_WITNESS_LAG = 32  # samples kept before the witness cubes are brought up to date (they only prove "near")
_PAIRS_DIRECT = 1 << 21  # up to this many sample-to-kept pairs: one matrix product, not the grid
_BAND = 1e-6  # relative: squared distances this close to the limit are decided by _chord_d2
_ROUNDING = 1e-12  # bound on the matrix-product distances' rounding, relative to |y|² + |k|²

_G = (1 + math.sqrt(5)) / 2
_FIRST_HALF = np.array(
    [
        [(-_G, 1, 0), (-1, 0, -_G), (-_G, -1, 0)],
        [(-1, 0, -_G), (-_G, -1, 0), (0, -_G, -1)],
        [(-_G, -1, 0), (0, -_G, -1), (0, -_G, 1)],
        [(-1, 0, -_G), (0, -_G, -1), (1, 0, -_G)],
        [(0, -_G, -1), (0, -_G, 1), (_G, -1, 0)],
        [(0, -_G, -1), (1, 0, -_G), (_G, -1, 0)],
        [(_G, -1, 0), (1, 0, -_G), (_G, 1, 0)],
        [(1, 0, -_G), (_G, 1, 0), (0, _G, -1)],
        [(1, 0, -_G), (0, _G, -1), (-1, 0, -_G)],
        [(0, _G, -1), (-_G, 1, 0), (-1, 0, -_G)],
    ],
    dtype=float,
)
#: The 20 icosahedron faces, (20, 3 vertices, 3), in ArduPilot's order.
TRIANGLES: NDArray[np.float64] = np.concatenate([_FIRST_HALF, -_FIRST_HALF])


def _split(tri: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mid triangles (..., 3, 3) and the 4 sub-triangles (..., 4, 3, 3) in ArduPilot's order."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ma, mb, mc = (a + b) / 2, (b + c) / 2, (c + a) / 2
    mid = np.stack([ma, mb, mc], axis=-2)
    subs = np.stack([mid, np.stack([a, ma, mc], -2), np.stack([ma, b, mb], -2), np.stack([mc, mb, c], -2)], axis=-3)
    return mid, subs


def _inverse_bases(tri: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of the matrix whose columns are the triangle's vertices: coefficients of a ray."""
    return np.linalg.inv(np.swapaxes(tri, -1, -2))


_SECTION_BLOCK = 4096  # vectors binned at once by sections_of
_FACE_CENTRES_T = np.ascontiguousarray((TRIANGLES.mean(axis=1) / np.linalg.norm(TRIANGLES.mean(axis=1), axis=1,
                                                                                keepdims=True)).T)
_MID, _SECTION_TRIANGLES = _split(TRIANGLES)
_MID_INV = _inverse_bases(_MID)
#: The 80 section triangles (80, 3, 3): section s = 4·face + sub.
SECTION_TRIANGLES: NDArray[np.float64] = _SECTION_TRIANGLES.reshape(NUM_SECTIONS, 3, 3)
_SECTION_MID, _CELL_TRIANGLES = _split(SECTION_TRIANGLES)
_SECTION_MID_INV = _inverse_bases(_SECTION_MID)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


#: Unit vectors through the centre of each section (80, 3) and display cell (320, 3).
SECTION_CENTRES: NDArray[np.float64] = _unit(SECTION_TRIANGLES.mean(axis=1))
DISPLAY_CENTRES: NDArray[np.float64] = _unit(_CELL_TRIANGLES.reshape(NUM_DISPLAY_CELLS, 3, 3).mean(axis=1))


def _sub_index(coef: NDArray[np.float64]) -> NDArray[np.int64]:
    """AP_GeodesicGrid ``_subtriangle_index``: x < 0 → 3, else y < 0 → 1, else z < 0 → 2, else 0."""
    return np.where(coef[:, 0] < 0, 3, np.where(coef[:, 1] < 0, 1, np.where(coef[:, 2] < 0, 2, 0)))


def sections_of(vectors: ArrayLike) -> NDArray[np.int64]:
    """Geodesic section (0..79) of each vector (N, 3) or (3,); −1 for a zero or non-finite vector."""
    v = np.atleast_2d(np.asarray(vectors, dtype=float))
    out = np.full(len(v), -1, dtype=np.int64)
    # in blocks: a block's products stay in the cache, and one (N, 20) BLAS product of a long
    # session's samples is several times slower (threads, fresh memory) on a busy machine
    for start in range(0, len(v), _SECTION_BLOCK):
        w = v[start:start + _SECTION_BLOCK]
        ok = np.all(np.isfinite(w), axis=1) & np.any(w != 0, axis=1)
        if not ok.all():
            w = w[ok]
        # The face the ray crosses (all three coefficients ≥ 0) is the one whose centre is nearest:
        # the icosahedron is regular, so the radial projections of its faces are the Voronoi cells
        # of their centres. One 20-column product instead of 60 coefficients; a ray exactly on an
        # edge takes the lower face.
        face = np.argmax(w @ _FACE_CENTRES_T, axis=1)
        m = _MID_INV[face]
        sections = 4 * face + _sub_index(m[:, :, 0] * w[:, 0:1] + m[:, :, 1] * w[:, 1:2] + m[:, :, 2] * w[:, 2:3])
        out[start:start + _SECTION_BLOCK][ok] = sections
    return out


def sections_lit(vectors: ArrayLike, min_count: int = 1) -> NDArray[np.bool_]:
    """80 bools: the sections at least ``min_count`` of ``vectors`` fall in (every vector counts,
    none is thinned away: a sliver of a section that only close neighbours reach stays lit)."""
    sections = sections_of(vectors)
    counts = np.bincount(sections[sections >= 0], minlength=NUM_SECTIONS)
    return counts >= max(1, int(min_count))


def section_of(vector: ArrayLike) -> int:
    """Geodesic section (0..79) of one vector, −1 for the zero vector (AP_GeodesicGrid::section)."""
    return int(sections_of(vector)[0])


def display_cells_of(vectors: ArrayLike) -> NDArray[np.int64]:
    """Display cell (0..319, nested: cell // 4 is the section) of each vector; −1 if undefined."""
    v = np.atleast_2d(np.asarray(vectors, dtype=float))
    sec = sections_of(v)
    out = np.full(len(v), -1, dtype=np.int64)
    ok = sec >= 0
    if np.any(ok):
        sub = _sub_index(np.einsum("nij,nj->ni", _SECTION_MID_INV[sec[ok]], v[ok]))
        out[ok] = 4 * sec[ok] + sub
    return out


def even_rows(sections: ArrayLike, *, max_rows: int | None = None, spread: float = 3.0) -> NDArray[np.int64]:
    """Indices (ascending) of the samples to fit on, given each one's section: every sample,
    except that no section keeps more than ``spread`` times the median count of the lit sections,
    nor more than the cap that keeps the total within ``max_rows``; a crowded section keeps
    samples evenly spaced in arrival order. Samples without a section (−1) are left out.

    The ML fit is unbiased however unevenly the sphere is sampled, and every sample lowers its
    variance, so nothing is dropped where the motion was even; the cap only stops one region
    (a vehicle held still, a pose the pilot lingered in) from outweighing the rest, where an
    unmodelled error there (a slow drift, a nearby disturbance) would otherwise steer the fit.
    """
    sec = np.asarray(sections, dtype=np.int64).reshape(-1)
    counts = np.bincount(sec[sec >= 0], minlength=NUM_SECTIONS)
    lit = counts[counts > 0]
    if not len(lit):
        return np.empty(0, dtype=np.int64)
    cap = max(1, int(spread * float(np.median(lit))))
    if max_rows is not None and np.minimum(counts, cap).sum() > max_rows:
        low, high = 1, cap  # the largest cap whose total fits: Σ min(counts, c) grows with c
        while low < high:
            mid = (low + high + 1) // 2
            low, high = (mid, high) if np.minimum(counts, mid).sum() <= max_rows else (low, mid - 1)
        cap = low
    order = np.argsort(sec, kind="stable")
    starts = np.searchsorted(sec[order], np.arange(NUM_SECTIONS))
    picked = []
    for s in np.flatnonzero(counts):
        rows = order[starts[s]:starts[s] + counts[s]]
        picked.append(rows if counts[s] <= cap else rows[np.linspace(0, counts[s] - 1, cap).round().astype(np.int64)])
    return np.sort(np.concatenate(picked))


def mask_to_bytes(mask: ArrayLike) -> bytes:
    """80 bools → MAG_CAL_PROGRESS.completion_mask: bit ``s % 8`` of byte ``s // 8``."""
    m = np.asarray(mask, dtype=bool).reshape(NUM_SECTIONS)
    out = bytearray(MASK_BYTES)
    for s in np.flatnonzero(m):
        out[s // 8] |= 1 << (s % 8)
    return bytes(out)


def mask_from_bytes(data: ArrayLike | bytes) -> NDArray[np.bool_]:
    """MAG_CAL_PROGRESS.completion_mask (10 bytes or ints) → 80 bools."""
    raw = bytes(bytearray(int(b) & 0xFF for b in data))
    if len(raw) != MASK_BYTES:
        raise ValueError(f"a completion mask has {MASK_BYTES} bytes, got {len(raw)}")
    return np.array([bool(raw[s // 8] >> (s % 8) & 1) for s in range(NUM_SECTIONS)])


def _chord_d2(raw_a: tuple[float, ...], raw_b: tuple[float, ...], m: tuple[float, ...] | None) -> float:
    """|A (a − b)|² of two raw samples in plain floats: the thinning test's own arithmetic, which
    every faster path defers to within ``_BAND`` of the limit (``m``: A row by row, None: A = I)."""
    d0, d1, d2 = raw_a[0] - raw_b[0], raw_a[1] - raw_b[1], raw_a[2] - raw_b[2]
    if m is not None:
        d0, d1, d2 = (m[0] * d0 + m[1] * d1 + m[2] * d2, m[3] * d0 + m[4] * d1 + m[5] * d2,
                      m[6] * d0 + m[7] * d1 + m[8] * d2)
    return d0 * d0 + d1 * d1 + d2 * d2


def _nearest(y: NDArray[np.float64], kept_y: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Squared distance from each row of ``y`` (N, 3) to the nearest row of ``kept_y`` (K, 3), that
    row, and a bound on the distance's rounding: |y|² + min (|k|² − 2 y·k), one matrix product
    per block, whose rounding stays below ``_ROUNDING`` × (|y|² + max |k|²)."""
    d2, which = np.empty(len(y)), np.empty(len(y), np.int64)
    k2 = np.einsum("ij,ij->i", kept_y, kept_y)
    y2 = np.einsum("ij,ij->i", y, y)
    twice_kept_t = -2.0 * kept_y.T
    rows = max(1, _PAIRS_BLOCK // max(1, len(kept_y)))
    for start in range(0, len(y), rows):
        block = y[start:start + rows]
        part = block @ twice_kept_t + k2
        best = part.argmin(axis=1)
        which[start:start + rows] = best
        d2[start:start + rows] = part[np.arange(len(block)), best] + y2[start:start + rows]
    return d2, which, _ROUNDING * (y2 + (k2.max() if len(k2) else 0.0))


def _nearest_within(y: NDArray[np.float64], kept_y: NDArray[np.float64], radius: float) -> NDArray[np.float64]:
    """Squared distance from each row of ``y`` (N, 3) to its nearest row of ``kept_y`` (K, 3)
    when one lies within ``radius``; inf, or the distance to some farther row, otherwise.

    A grid of cubes of side 2·radius holds the kept rows (sorted by cube): every row within
    ``radius`` of a point lies in the 2 × 2 × 2 cubes around it (its own and the neighbour on
    the side it is nearer to, per axis), so each point is compared with those few rows only,
    whatever the size of the kept set or the speed of the motion. The distances are plain
    differences, squared and summed.
    """
    n = len(y)
    best = np.full(n, np.inf)
    if not len(kept_y) or not n or not radius > 0:
        return best
    side = 2.0 * radius
    kept_cell = np.floor(kept_y / side).astype(np.int64)
    corner = np.floor(y / side - 0.5).astype(np.int64)  # the lower corner of each point's 2 × 2 × 2 cubes
    low = np.minimum(kept_cell.min(axis=0), corner.min(axis=0))
    span = np.maximum(kept_cell.max(axis=0), corner.max(axis=0) + 1) - low + 1
    stride = np.array([span[1] * span[2], span[2], 1], dtype=np.int64)
    kept_key = (kept_cell - low) @ stride
    order = np.argsort(kept_key, kind="stable")
    sorted_y = kept_y[order]
    cubes, first, counts = np.unique(kept_key[order], return_index=True, return_counts=True)
    base = (corner - low) @ stride
    for offset in (0, 1, stride[1], stride[1] + 1, stride[0], stride[0] + 1, stride[0] + stride[1],
                   stride[0] + stride[1] + 1):
        key = base + offset
        at = np.minimum(np.searchsorted(cubes, key), len(cubes) - 1)
        hit = np.flatnonzero(cubes[at] == key)
        if not len(hit):
            continue
        start, count = first[at[hit]], counts[at[hit]]
        for j in range(int(count.max())):
            more = np.flatnonzero(count > j)
            rows = hit[more]
            d = y[rows] - sorted_y[start[more] + j]
            best[rows] = np.minimum(best[rows], np.einsum("ij,ij->i", d, d))
    return best


class _Witnesses:
    """Cubes of side ¾ chord, each with the kept sample nearest to its centre among those within
    chord + half a cube's diagonal of it: the first candidate witness of a sample in that cube
    (consecutive samples of a stream fall in the cubes of the samples kept around them, so one
    look-up and one distance settle most). A witness only ever proves "near"; a sample it does
    not settle is measured against the kept set (:func:`_nearest_within`)."""

    _BITS = 21
    _BIAS = 1 << 20

    def __init__(self, chord_ut: float) -> None:
        self.chord_ut = chord_ut
        self.side = 0.75 * chord_ut  # bigger: fewer cubes to enter a kept sample in, smaller: surer witnesses
        self.reach = chord_ut + self.side * math.sqrt(3.0) / 2.0
        self.n = 0  # kept samples entered
        self.keys = np.empty(0, np.int64)
        self.owner = np.empty(0, np.int64)
        self.dist = np.empty(0)
        width = math.ceil(2 * self.reach / self.side) + 1
        grid = np.arange(width)
        self._offsets = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)

    def _key(self, cells: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        c = cells + self._BIAS
        ok = ((c >= 0) & (c < (1 << self._BITS))).all(axis=1)
        return (c[:, 0] << (2 * self._BITS)) | (c[:, 1] << self._BITS) | c[:, 2], ok

    def update(self, kept_y: NDArray[np.float64]) -> None:
        """Enter the kept samples from ``self.n`` to ``len(kept_y)``."""
        new = kept_y[self.n:]
        if not len(new):
            return
        base = np.floor((new - self.reach) / self.side).astype(np.int64)
        cells = (base[:, None, :] + self._offsets[None]).reshape(-1, 3)
        owner = np.repeat(np.arange(self.n, len(kept_y)), len(self._offsets))
        d = np.linalg.norm((cells + 0.5) * self.side - kept_y[owner], axis=1)
        keys, ok = self._key(cells)
        keep = ok & (d <= self.reach)
        keys, owner, d = keys[keep], owner[keep], d[keep]
        order = np.lexsort((d, keys))  # the new entries only; then merged into the sorted table
        keys, owner, d = keys[order], owner[order], d[order]
        first = np.r_[True, keys[1:] != keys[:-1]]
        keys, owner, d = keys[first], owner[first], d[first]
        at = np.minimum(np.searchsorted(self.keys, keys), max(0, len(self.keys) - 1))
        known = (self.keys[at] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        closer = known & (d < (self.dist[at] if len(self.keys) else d))
        self.owner[at[closer]], self.dist[at[closer]] = owner[closer], d[closer]
        fresh = ~known
        where = np.searchsorted(self.keys, keys[fresh])
        self.keys = np.insert(self.keys, where, keys[fresh])
        self.owner = np.insert(self.owner, where, owner[fresh])
        self.dist = np.insert(self.dist, where, d[fresh])
        self.n = len(kept_y)

    def near(self, y: NDArray[np.float64], kept_y: NDArray[np.float64], limit: float) -> NDArray[np.bool_]:
        """Samples whose cube's witness lies within the chord (clear of the rounding band)."""
        near = np.zeros(len(y), bool)
        if not len(self.keys):
            return near
        keys, ok = self._key(np.floor(y / self.side).astype(np.int64))
        at = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        hit = np.flatnonzero(ok & (self.keys[at] == keys))
        d = y[hit] - kept_y[self.owner[at[hit]]]
        near[hit] = np.einsum("ij,ij->i", d, d) < limit * (1 - _BAND)
        return near


class CoverageMap:
    """Coverage of one compass: thinned samples, their sections and display cells.

    ``add`` decides whether a sample is kept (the one place that does); kept samples measure
    coverage. The caller keeps the raw stream and fits all of it (:func:`even_rows`).
    """

    def __init__(self, calibration: Calibration | None = None, *, min_angle_deg: float = DEFAULT_MIN_ANGLE_DEG):
        if not 0 <= min_angle_deg < 90:
            raise ValueError("min_angle_deg must be in [0, 90)")
        self.min_angle_deg = float(min_angle_deg)
        self._chord = 2 * math.sin(math.radians(self.min_angle_deg) / 2)
        self._kept = np.empty((256, 3))
        self._n = 0
        self._seen = 0
        self._nonfinite = 0
        self._offered: list[NDArray[np.float64]] = []  # queued by offer, judged before any read
        self._n_offered = 0
        self._calibration = calibration
        self._cells = np.empty(0, dtype=np.int64)  # display cell of each kept sample binned so far
        self._counts = np.zeros(NUM_SECTIONS, dtype=np.int64)
        self._cell_counts = np.zeros(NUM_DISPLAY_CELLS, dtype=np.int64)
        self._dirty = True
        self._block = _BLOCK  # samples extend judges at once against the kept set
        # the kept samples in the metric's frame (A·x), for the first _metric_n of them, and the
        # last sample whose distance to the kept set add measured: (A·x, distance) (see add)
        self._metric_kept = np.empty((256, 3))
        self._metric_n = 0
        self._anchor: tuple[tuple[float, float, float], float] | None = None
        self._witnesses: _Witnesses | None = None  # extend's first candidates (the metric's frame)
        self._matrix_rows = self._rows_of(calibration)

    # -- the estimate ------------------------------------------------------------------------
    @property
    def calibration(self) -> Calibration | None:
        """The estimate directions are measured with (None: raw directions, radius 20 µT)."""
        return self._calibration

    @property
    def radius_ut(self) -> float:
        return self._calibration.field_strength if self._calibration is not None else INITIAL_RADIUS_UT

    def recentre(self, calibration: Calibration) -> None:
        """Adopt a new estimate and re-bin every kept sample (the kept set itself is unchanged)."""
        self._judge_offered()
        self._calibration = calibration
        self._dirty = True
        self._metric_n, self._anchor = 0, None  # distances are measured anew in the new metric
        self._witnesses = None
        self._matrix_rows = self._rows_of(calibration)

    @staticmethod
    def _rows_of(calibration: Calibration | None) -> tuple[float, ...] | None:
        return None if calibration is None else tuple(float(v) for v in np.asarray(calibration.matrix).reshape(9))

    def refine(self, factor: float = math.sqrt(2), min_angle_floor_deg: float = 1.0) -> bool:
        """Shrink the thinning angle (default: half the area per kept sample) so that a covered
        sphere keeps collecting, for a noisy sensor whose fit needs more samples than the
        onboard spacing allows. Kept samples stay; returns False once at the floor."""
        self._judge_offered()
        new = max(min_angle_floor_deg, self.min_angle_deg / factor)
        if new >= self.min_angle_deg:
            return False
        self.min_angle_deg = new
        self._chord = 2 * math.sin(math.radians(new) / 2)
        return True

    # -- samples -----------------------------------------------------------------------------
    def add(self, raw_ut: ArrayLike) -> bool:
        """Offer one raw sample (3,) µT; True if it was kept (far enough from every kept one).

        The distance to the kept set, f(x) = min |A(x − k)|, is 1-Lipschitz and only falls as the
        set grows, so f(x) ≤ f(a) + |A(x − a)| for the last sample a whose f was measured: while
        that bound is below the chord, the sample is dropped without scanning the kept set (at a
        stream's rate the vehicle turns a fraction of the chord between samples).
        """
        x = np.asarray(raw_ut, dtype=float).reshape(3)
        if self._offered:
            self._judge_offered()
        self._seen += 1
        x0, x1, x2 = x.tolist()
        if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
            self._nonfinite += 1
            return False
        m = self._matrix_rows
        y = (x0, x1, x2) if m is None else (m[0] * x0 + m[1] * x1 + m[2] * x2, m[3] * x0 + m[4] * x1 + m[5] * x2,
                                            m[6] * x0 + m[7] * x1 + m[8] * x2)
        if self._n:
            limit = (self._chord * self.radius_ut) ** 2
            if self._anchor is not None:
                (a0, a1, a2), f = self._anchor
                if f + math.sqrt((y[0] - a0) ** 2 + (y[1] - a1) ** 2 + (y[2] - a2) ** 2) < \
                        math.sqrt(limit) * (1 - _BAND):
                    return False
            d2s, _, rounding = _nearest(np.array([y]), self._metric(self._n))
            d2 = float(d2s[0])
            self._anchor = (y, math.sqrt(max(d2, 0.0) + float(rounding[0])))  # an upper bound, as the test needs
            if self._decide(d2, x, limit, self._n, float(rounding[0])):
                return False
        self._keep(x)
        self._anchor = (y, 0.0)
        return True

    def extend(self, raw_ut: ArrayLike) -> int:
        """Offer many samples (N, 3) in order; returns how many were kept: the decisions of
        :meth:`add` on each in turn, in bulk.

        A sample is dropped when it is closer than the chord to *any* kept sample, and the kept set
        only grows, so in each block the samples near one kept before it are dropped at once: the
        kept samples near each one come from a grid (:func:`_nearest_within`), so the cost does
        not grow with the kept set nor depend on the motion (a two-hour tumble's every sample is
        new). The few left, far from every sample kept before the block, are then judged in
        order. A repeat of the sample before is dropped first.
        """
        self._judge_offered()
        return self._judge(np.asarray(raw_ut, dtype=float).reshape(-1, 3))

    def offer(self, raw_ut: ArrayLike) -> None:
        """Queue samples (N, 3) for :meth:`extend`, for a caller that needs no count back (a
        replay's stretches): they are judged in order, in big blocks, before anything reads the
        map or offers a sample otherwise, so every decision is :meth:`add`'s."""
        x = np.array(raw_ut, dtype=float).reshape(-1, 3)
        self._offered.append(x)
        self._n_offered += len(x)
        if self._n_offered >= _OFFER_BATCH:
            self._judge_offered()

    def _judge_offered(self) -> None:
        if self._offered:
            x = self._offered[0] if len(self._offered) == 1 else np.concatenate(self._offered)
            self._offered, self._n_offered = [], 0
            self._judge(x)

    def _judge(self, x: NDArray[np.float64]) -> int:
        finite = np.isfinite(x).all(axis=1)
        self._seen += int((~finite).sum())
        self._nonfinite += int((~finite).sum())
        x = x[finite]
        if len(x) > 1 and self._chord * self.radius_ut > 0:
            # a reading equal to the one before (ArduPilot sends each compass read twice) lies
            # where that one was judged: kept (distance 0) or near one kept, so it adds nothing
            repeat = np.r_[False, (x[1:] == x[:-1]).all(axis=1)]
            self._seen += int(repeat.sum())
            x = x[~repeat]
        n_kept, start = 0, 0
        while start < len(x):
            block = self._block
            kept = self._extend_block(x[start:start + block])
            n_kept += kept
            start += block
            # few new samples kept: the kept set knows the sphere, so take bigger blocks (from one
            # call to the next too: a recording comes in many short batches)
            self._block = _BLOCK if kept * 16 > block else min(64 * _BLOCK, 2 * block)
        return n_kept

    def _extend_block(self, x: NDArray[np.float64]) -> int:
        limit = (self._chord * self.radius_ut) ** 2
        n_before = self._n
        y = self._to_metric(x)
        if n_before:
            kept_y = self._metric(n_before)
            chord_ut = math.sqrt(limit)
            if self._witnesses is None or self._witnesses.chord_ut != chord_ut or self._witnesses.n > n_before:
                self._witnesses = _Witnesses(chord_ut)
            if n_before - self._witnesses.n >= _WITNESS_LAG or n_before < 4 * _WITNESS_LAG:
                self._witnesses.update(kept_y)  # a few samples kept since only fall to the search
            near = self._witnesses.near(y, kept_y, limit)
            # the others against every kept sample: few of them, one matrix product; many, the grid
            rest = np.flatnonzero(~near)
            if len(rest) * len(kept_y) <= _PAIRS_DIRECT:
                d2, _, rounding = _nearest(y[rest], kept_y)
            else:
                d2, rounding = _nearest_within(y[rest], kept_y, chord_ut * (1 + _BAND)), np.zeros(len(rest))
            near[rest] = d2 < limit
            for k in np.flatnonzero(np.abs(d2 - limit) <= _BAND * limit + rounding).tolist():
                near[rest[k]] = self._decide(float(d2[k]), x[rest[k]], limit, n_before, float(rounding[k]))
            self._seen += int(near.sum())
            x, y = x[~near], y[~near]
        n_kept = 0
        for start in range(0, len(x), _BLOCK):  # far from every sample kept before: judged in order
            n_kept += self._keep_greedily(x[start:start + _BLOCK], y[start:start + _BLOCK], limit, n_before)
        return n_kept

    def _keep_greedily(self, x: NDArray[np.float64], y: NDArray[np.float64], limit: float, n_before: int) -> int:
        """Keep each of ``x`` (metric frame ``y``) in turn unless it is within the chord of one kept
        since ``n_before`` or of one kept before it here: all those distances at once, then the
        greedy pass."""
        self._seen += len(x)
        new_y = self._metric(self._n)[n_before:]
        near_new = self._close(x, y, self._kept[n_before:self._n], new_y, limit).any(axis=1)
        free = np.flatnonzero(~near_new)
        near_each = self._close(x[free], y[free], x[free], y[free], limit)
        chosen: list[int] = []
        blocked = np.zeros(len(free), bool)  # near one chosen before (the chord test is symmetric)
        for i in range(len(free)):
            if not blocked[i]:
                chosen.append(int(free[i]))
                blocked |= near_each[i]
        for i in chosen:
            self._keep(x[i])
        return len(chosen)

    def _close(self, x: NDArray[np.float64], y: NDArray[np.float64], kept: NDArray[np.float64],
               kept_y: NDArray[np.float64], limit: float) -> NDArray[np.bool_]:
        """(len(x), len(kept)): x[i] lies within the chord of kept[j] (metric frames y, kept_y; the
        squared distances as in :func:`_nearest`)."""
        y2, k2 = np.einsum("ij,ij->i", y, y)[:, None], np.einsum("ij,ij->i", kept_y, kept_y)
        d2 = y2 + k2 - 2.0 * (y @ kept_y.T)
        close = d2 < limit
        m = self._matrix_rows
        for i, j in np.argwhere(np.abs(d2 - limit) <= _BAND * limit + _ROUNDING * (y2 + k2)).tolist():
            close[i, j] = _chord_d2(tuple(kept[j].tolist()), tuple(x[i].tolist()), m) < limit
        return close

    def _decide(self, d2_min: float, x: NDArray[np.float64], limit: float, stop: int, rounding: float) -> bool:
        """Whether ``x`` lies within the chord of a kept sample ``0 … stop − 1``, given the nearest
        squared distance measured in bulk: within ``_BAND`` of the limit (or of the bulk
        arithmetic's ``rounding``), by :func:`_chord_d2`."""
        if abs(d2_min - limit) > _BAND * limit + rounding:
            return d2_min < limit
        point, m = tuple(x.tolist()), self._matrix_rows
        return any(_chord_d2(tuple(k), point, m) < limit for k in self._kept[:stop].tolist())

    def _to_metric(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return x if self._calibration is None else x @ np.asarray(self._calibration.matrix).T

    def _metric(self, stop: int) -> NDArray[np.float64]:
        """The first ``stop`` kept samples in the metric's frame, transforming only those new."""
        if stop > self._metric_n:
            if len(self._metric_kept) < len(self._kept):
                grown = np.empty_like(self._kept)
                grown[:self._metric_n] = self._metric_kept[:self._metric_n]
                self._metric_kept = grown
            self._metric_kept[self._metric_n:stop] = self._to_metric(self._kept[self._metric_n:stop])
            self._metric_n = stop
        return self._metric_kept[:stop]

    def _keep(self, x: NDArray[np.float64]) -> None:
        if self._n == len(self._kept):
            self._kept = np.concatenate([self._kept, np.empty_like(self._kept)])
        self._kept[self._n] = x
        self._n += 1

    @property
    def n_seen(self) -> int:
        """Samples offered so far (kept, near one kept, or not finite)."""
        self._judge_offered()
        return self._seen

    @property
    def n_rejected_nonfinite(self) -> int:
        self._judge_offered()
        return self._nonfinite

    @property
    def kept_ut(self) -> NDArray[np.float64]:
        """The kept raw samples (M, 3) µT, in arrival order (a copy)."""
        self._judge_offered()
        return self._kept[: self._n].copy()

    @property
    def n_kept(self) -> int:
        self._judge_offered()
        return self._n

    def directions(self, raw_ut: ArrayLike | None = None) -> NDArray[np.float64]:
        """Unit corrected directions A (raw − b)/|…| of ``raw_ut`` (default: the kept samples)."""
        if raw_ut is None:
            self._judge_offered()
        x = self._kept[: self._n] if raw_ut is None else np.atleast_2d(np.asarray(raw_ut, dtype=float))
        v = self._calibration.correct(x) if self._calibration is not None else x
        n = np.linalg.norm(v, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, v / n, 0.0)

    def direction(self, raw_ut: ArrayLike) -> NDArray[np.float64]:
        """:meth:`directions` of one sample (3,): the same arithmetic without the batch overhead,
        for the per-sample callers (the coach, at the stream's rate)."""
        x = np.asarray(raw_ut, dtype=float).reshape(3)
        v = self._calibration.correct(x) if self._calibration is not None else x
        n = math.sqrt(float(v @ v))
        return v / n if n > 0 else np.zeros(3)

    # -- coverage ----------------------------------------------------------------------------
    def _rebin(self) -> None:
        """Sections and display cells of the kept samples: all of them again after the estimate
        changed (``recentre``), else only those kept since, added to the counts (a sample's cell
        depends on it alone): asked after every sample, this stays O(new samples)."""
        self._judge_offered()
        start = 0 if self._dirty else len(self._cells)
        if start == self._n and not self._dirty:
            return
        cells = display_cells_of(self.directions(self._kept[start:self._n])) if self._n > start \
            else np.empty(0, dtype=np.int64)
        new = np.bincount(cells[cells >= 0], minlength=NUM_DISPLAY_CELLS)
        if start == 0:
            self._cells, self._cell_counts = cells, new
        else:
            self._cells = np.concatenate([self._cells, cells])
            self._cell_counts = self._cell_counts + new
        self._counts = self._cell_counts.reshape(NUM_SECTIONS, 4).sum(axis=1)  # cells nest: cell // 4 = section
        self._dirty = False

    @property
    def section_counts(self) -> NDArray[np.int64]:
        """Kept samples per section (80,)."""
        self._rebin()
        return self._counts.copy()

    @property
    def mask(self) -> NDArray[np.bool_]:
        """80 bools: section lit by at least one kept sample."""
        return self.section_counts > 0

    @property
    def display_mask(self) -> NDArray[np.bool_]:
        """320 bools on the display grid."""
        self._rebin()
        return self._cell_counts > 0

    @property
    def n_lit(self) -> int:
        return int(np.count_nonzero(self.mask))

    @property
    def fraction(self) -> float:
        """Share of the 80 sections lit (0..1)."""
        return self.n_lit / NUM_SECTIONS

    def completion_mask_bytes(self) -> bytes:
        """The mask as MAG_CAL_PROGRESS.completion_mask (10 bytes)."""
        return mask_to_bytes(self.mask)
