"""A trajectory as a sequence of segments: a path followed with a 1-DoF Ruckig time law, or a
dwell at a point. Every segment starts and ends at rest, so p, v and a are continuous."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trajectories.errors import TrajectoryError, finite_positive, points3, vec3
from trajectories.paths import LinePath, Path
from trajectories.profile import ScalarProfile

FloatArray = NDArray[np.float64]


class Samples(NamedTuple):
    """Reference at n times: each field is (n, 3) (or (3,) for a scalar time)."""

    p_mm: FloatArray
    v_mm_s: FloatArray
    a_mm_s2: FloatArray
    j_mm_s3: FloatArray


@dataclass(frozen=True)
class SegmentInfo:
    """Which segment is active: index in ``segments``, kind ("approach", "edge", "line",
    "arc", "dwell"), a label for logs, and its time span [t_start_s, t_end_s)."""

    index: int
    kind: str
    label: str
    t_start_s: float
    t_end_s: float


class MotionSegment:
    """``path`` followed by a rest-to-rest time law s(τ) whose limits (V mm/s, A mm/s²,
    J mm/s³) the caller chose so the Cartesian limits hold on this path."""

    def __init__(
        self,
        kind: str,
        label: str,
        path: Path,
        v_max_mm_s: float,
        a_max_mm_s2: float,
        j_max_mm_s3: float,
    ) -> None:
        self.kind = kind
        self.label = label
        self.path = path
        self.profile = ScalarProfile(path.length_mm, v_max_mm_s, a_max_mm_s2, j_max_mm_s3)
        self.duration_s = self.profile.duration_s
        self.start_mm = path.derivatives(0.0)[0]
        self.end_mm = path.derivatives(path.length_mm)[0]

    def evaluate(self, tau_s: FloatArray) -> Samples:
        s, sd, sdd, sddd = self.profile.evaluate(tau_s)
        p, d1, d2, d3 = self.path.derivatives(s)
        sd, sdd, sddd = sd[..., None], sdd[..., None], sddd[..., None]
        return Samples(
            p,
            sd * d1,
            sdd * d1 + sd**2 * d2,
            sddd * d1 + 3.0 * sd * sdd * d2 + sd**3 * d3,
        )


class DwellSegment:
    """Rest at ``point_mm`` for ``duration_s`` seconds."""

    def __init__(self, label: str, point_mm: ArrayLike, duration_s: float) -> None:
        self.kind = "dwell"
        self.label = label
        self.start_mm = vec3("point_mm", point_mm)
        self.end_mm = self.start_mm
        self.duration_s = finite_positive("dwell_s", duration_s)

    def evaluate(self, tau_s: FloatArray) -> Samples:
        p = np.broadcast_to(self.start_mm, (*np.shape(tau_s), 3)).copy()
        zero = np.zeros_like(p)
        return Samples(p, zero, zero.copy(), zero.copy())


Segment = MotionSegment | DwellSegment


class PiecewiseTrajectory:
    """Segments back to back from t = 0. ``vertices_mm`` (N, 3) lists the points visited in
    order (for the cube: its vertices, without the approach start). Sampling before 0 or
    after ``duration_s`` returns rest at the first start or the last end point."""

    def __init__(self, segments: Sequence[Segment], vertices_mm: ArrayLike) -> None:
        if not segments:
            raise TrajectoryError("segments", "need at least one segment")
        for i in range(1, len(segments)):
            gap = float(np.linalg.norm(segments[i].start_mm - segments[i - 1].end_mm))
            if gap > 1e-9:
                raise TrajectoryError(
                    f"segments[{i}]", f"starts {gap} mm away from the end of segment {i - 1}"
                )
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.vertices_mm: FloatArray = points3("vertices_mm", vertices_mm)
        durations = np.array([seg.duration_s for seg in self.segments])
        self._t_start: FloatArray = np.concatenate(([0.0], np.cumsum(durations)[:-1]))
        self._t_start_list = [float(x) for x in self._t_start]
        self._infos = tuple(
            SegmentInfo(i, s.kind, s.label, t0, t0 + s.duration_s)
            for i, (s, t0) in enumerate(zip(self.segments, self._t_start_list, strict=True))
        )
        self.duration_s = float(np.sum(durations))
        self.start_mm: FloatArray = self.segments[0].start_mm.copy()
        self.end_mm: FloatArray = self.segments[-1].end_mm.copy()

    def segment_times_s(self) -> FloatArray:
        """Segment boundaries (n_segments + 1,), s: starts, then the total duration."""
        return np.append(self._t_start, self.duration_s)

    def _index(self, t: FloatArray) -> NDArray[np.intp]:
        idx = np.searchsorted(self._t_start, t, side="right") - 1
        return np.clip(idx, 0, len(self.segments) - 1)

    def _scalar_index(self, t: float) -> int:
        """The segment index at one time (``_index`` for a plain float, by bisection)."""
        return max(0, min(bisect.bisect_right(self._t_start_list, t) - 1, len(self.segments) - 1))

    def sample_array(self, t_s: ArrayLike) -> Samples:
        """Reference at each time in ``t_s`` (s): p mm, v mm/s, a mm/s², j mm/s³, each
        (n, 3) for n times, or (3,) for a scalar. NaN times raise."""
        t = np.asarray(t_s, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise TrajectoryError("t_s", "times must be finite")
        flat = np.atleast_1d(t).ravel()
        out = [np.zeros((flat.size, 3)) for _ in range(4)]
        idx = self._index(flat)
        for i in np.unique(idx):
            mask = idx == i
            seg_samples = self.segments[int(i)].evaluate(flat[mask] - self._t_start[i])
            for dst, src in zip(out, seg_samples, strict=True):
                dst[mask] = src
        shape = (*t.shape, 3)
        return Samples(*(x.reshape(shape) for x in out))

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p_mm, v_mm_s, a_mm_s2) at time ``t_s`` (s), each a length-3 array."""
        t = float(t_s)
        if not math.isfinite(t):
            raise TrajectoryError("t_s", "times must be finite")
        i = self._scalar_index(t)
        seg = self.segments[i]
        if isinstance(seg, MotionSegment) and isinstance(seg.path, LinePath):
            # The loop's one sample per cycle: a straight edge needs no array machinery.
            s, sd, sdd = seg.profile.evaluate_scalar(t - self._t_start_list[i])
            p0, d = seg.path.start_and_direction
            return (
                np.array([p0[0] + s * d[0], p0[1] + s * d[1], p0[2] + s * d[2]]),
                np.array([sd * d[0], sd * d[1], sd * d[2]]),
                np.array([sdd * d[0], sdd * d[1], sdd * d[2]]),
            )
        p, v, a, _ = self.sample_array(t)
        return p, v, a

    def segment_at(self, t_s: float) -> SegmentInfo:
        """The segment active at ``t_s`` (the first before 0, the last from the end on)."""
        t = float(t_s)
        if not math.isfinite(t):
            raise TrajectoryError("t_s", f"must be finite, got {t_s!r}")
        return self._infos[self._scalar_index(t)]

    def segment_infos(self) -> tuple[SegmentInfo, ...]:
        """All segments in order with their time spans."""
        return self._infos
