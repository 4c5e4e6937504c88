"""002's teach-and-transfer model: taught forces with their shapes, and the transfer F' = T(F) of a
taught force to a desired shape by rigid then non-rigid CPD (002 III-A, III-B).

``teach(samples)`` keeps each taught press sequence (one force for a single press, several for
002 IV-B's presses through a mould) with the clouds of the shape before (PC_init) and after
(PC_teach). Each force F (point p where the finger meets the object or the mould, direction d,
magnitude f) leaves a dent read on PC_teach along F's line: the points within ``probe_radius``
of the line p + t d give the dent's bottom h = p + delta d (delta: its depth behind p); with
``probe_band``, the points within ``probe_radius`` of the line's vertical plane in that band of
heights, the nearest of them (a mould hides the side the finger pressed; its top shows the
flattened face). The k-th presses of the library's entries give the k-th press's taught
force-depth curve, its (delta, f) pairs.

``plan(initial, desired)`` -> [F'_1, ...] (the chosen entry's presses, in its order):

1. Beyond 002 (its stated limitation): the test's initial cloud is registered to the taught
   initial by rigid CPD with scale, T0: taught frame -> test frame; the desired cloud is taken
   back into the taught frame by T0^-1.
2. Each PC_teach is registered to the desired by rigid CPD (002 III). A disc's likelihood is
   nearly flat in yaw (only the dent tells the turns apart), so the registration starts turned
   by the angle between the dents (``dent_azimuth``: where the rim of PC_teach, and of the
   desired, lies farthest inside PC_init's), and after EM it is turned back about the vertical
   so the dents line up (``turn_dent_onto``: EM drifts 20-40 degrees towards lining up how two
   cameras sampled the clouds); where no dent is seen, from ``yaw_starts`` turns, the best kept
   (with ``fixture``, steps 1 and 2 are the identity: an object held in a fixture does not move).
   The taught force whose registration fits best is chosen: the smallest RMS difference between
   the rims (``rim_profile``) of the moved PC_teach and of the desired (a Chamfer distance is
   dominated by how the two clouds were sampled, a few mm, against dents of one or two); with
   ``probe_band``, the outer edge of that band (EDGE_PERCENTILE: a top face's outline).
3. Non-rigid CPD (002 eqs. 8-9) from the rigidly moved PC_teach onto the desired, started at the
   rigid fit's variance, gives the displacement field v. Each taught force is moved by
   T = v o (R, t): p_r = R p + t, d' = R d, h_r = R h + t; v(h_r) = T(h) - h_r moves the dent:
   its part along d' deepens it, delta' = delta + v(h_r) . d' (with ``depth_from`` "desired",
   delta' is read on the desired cloud along the moved force's line instead, as the taught
   depths were: a field smooth enough not to slide points along the surface follows a dent's
   depth only in part, a flattened side's not at all, on dough-square-v0); with ``shift_point`` its part
   across d' moves the point, p' = p_r + v(h_r) - (v(h_r) . d') d' (002's F' = T(F) in full;
   off by default: on dough-indent-v0's seeds 0-9 that shift, 1-17 degrees, took the press 1-12
   degrees farther from the goal's dent than p_r on 8 seeds and 1 degree nearer on 2: where a
   camera missed the side, the field pulls the taught dent towards the nearest seen points);
   f' = its press's taught curve at delta' (linear between taught depths, presses of one depth
   merged at their mean force, extrapolated by the end segments, clipped to ``force_margin``
   beyond the taught magnitudes).
4. F' is taken to the test's frame by T0.

The DeformationModel protocol's velocity inverse does not apply (``command`` raises StagesMismatch);
``observe`` and ``fit`` learn nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import checked_points, farthest_point_subset
from shapeservo.errors import BadInput, NotFitted, PlanFailed, StagesMismatch
from shapeservo.tracking.cpd import check_parameter, nonrigid_cpd, rigid_cpd
from shapeservo.types import ExplorationBatch, Force, PointCloud, TeachSample, as_array, check_number


@dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, float) @ self.rotation.T + self.translation

    def inverse(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, float) - self.translation) @ self.rotation / self.scale

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))


def map_force(force: Force, transform: Similarity) -> Force:
    """``force`` moved by a similarity: its point by the whole transform, its direction by the
    rotation, its magnitude unchanged."""
    return Force(transform(force.point[None])[0], transform.rotation @ force.direction, force.magnitude)


def yaw_rotation(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid_multistart(target: np.ndarray, source: np.ndarray, turns: list[float], w: float, scale: bool,
                     iterations: int) -> tuple[Similarity, float]:
    """The best (smallest final sigma^2) of rigid CPDs of ``source`` (M, 3) onto ``target`` (N, 3),
    each started with the source turned about the vertical through its centroid by one of
    ``turns`` (rad); (the composed similarity, its sigma^2)."""
    centre = source.mean(axis=0)
    fits = []
    for angle in turns:
        turn = yaw_rotation(angle)
        result = rigid_cpd(target, (source - centre) @ turn.T + centre, w=w, scale=scale, max_iterations=iterations)
        translation = result.scale * result.rotation @ (centre - turn @ centre) + result.translation
        fits.append((Similarity(float(result.scale), result.rotation @ turn, translation), float(result.sigma2)))
    return min(fits, key=lambda fit: fit[1])


def rim_profile(points: np.ndarray, centre: np.ndarray, sectors: int, band: tuple[float, float],
                percentile: float = 50.0) -> np.ndarray:
    """(sectors,) the ``percentile``-th percentile of the distances (m) from the vertical through
    ``centre`` of the points of ``points`` (N, 3) in each azimuth sector whose height lies in
    ``band`` (fractions of the cloud's height range): the object's rim as seen from its axis
    (the median of the side by default); NaN in an empty sector."""
    z = points[:, 2]
    lo, hi = z.min() + np.multiply(band, np.ptp(z))
    side = points[(z >= lo) & (z <= hi)]
    radius = np.linalg.norm(side[:, :2] - centre[:2], axis=1)
    angle = np.arctan2(side[:, 1] - centre[1], side[:, 0] - centre[0])
    sector = ((angle + np.pi) / (2 * np.pi) * sectors).astype(int) % sectors
    return np.array([np.percentile(radius[sector == k], percentile) if np.any(sector == k) else np.nan
                     for k in range(sectors)])


def rim_difference(rim: np.ndarray, wanted: np.ndarray) -> float:
    """The RMS difference (m) of two rim profiles (sectors,) over the sectors both saw; inf when
    they saw none in common (nothing to compare: the worst score)."""
    both = np.isfinite(rim) & np.isfinite(wanted)
    return float(np.sqrt(np.mean((rim[both] - wanted[both]) ** 2))) if both.any() else np.inf


# A cloud of fewer points carries no dent through CPD (the desired cloud cut to 5 points gave a force
# tilted 20 degrees); the tasks' clouds have 1024.
MIN_CLOUD_POINTS = 100
RIM_SECTORS, RIM_BAND = 36, (0.25, 0.75)  # 10 degree sectors of the middle half of the height
# the top face's outer edge: two cameras never see the whole side of a round object (each misses
# where the side turns away from it: 40-50 degrees around two azimuths here) but see the top all round
EDGE_BAND, EDGE_PERCENTILE = (0.85, 1.0), 98.0


def without_offset(deficit: np.ndarray, dent_sectors: int = 3) -> np.ndarray:
    """A rim deficit (sectors,) (NaN: unseen) less what a shape a little larger, smaller or off
    centre gives (a + b cos + c sin of the azimuth, fitted by least squares away from the peak
    sector and ``dent_sectors`` either side of it, where the dent is); unseen sectors 0. A
    registration's sub-millimetre shift would otherwise read as a dent as deep as the shift."""
    sectors = len(deficit)
    angle = 2 * np.pi * (np.arange(sectors) + 0.5) / sectors
    seen = np.isfinite(deficit)
    basis = np.column_stack([np.ones(sectors), np.cos(angle), np.sin(angle)])
    peak = int(np.nanargmax(deficit)) if seen.any() else 0
    away = np.abs((np.arange(sectors) - peak + sectors // 2) % sectors - sectors // 2) > dent_sectors
    fit = seen & away
    if fit.sum() < 6:  # too little of the rim seen to tell an offset from a dent
        return np.nan_to_num(deficit, nan=0.0)
    coefficients = np.linalg.lstsq(basis[fit], deficit[fit], rcond=None)[0]
    return np.where(seen, deficit - basis @ coefficients, 0.0)


def dent_azimuth(shape: np.ndarray, reference: np.ndarray, threshold: float, edge_threshold: float | None = None,
                 sectors: int = RIM_SECTORS) -> float | None:
    """The azimuth (rad, about the vertical through ``reference``'s centroid) where the rim of
    ``shape`` (N, 3) lies farthest inside the rim of ``reference`` (M, 3): the peak of the side's
    deficit (``rim_profile``, ``without_offset``, ``deficit_peak``); None when nowhere by more
    than ``threshold`` m.
    With ``edge_threshold``, a dent the side shows nowhere is looked for on the top face's edge
    (EDGE_BAND) in the sectors where either cloud's side was not seen, by more than
    ``edge_threshold`` m (the edge is noisier and dents less there). Made for 002's presses on the
    side of a roughly round object; it only starts the rigid registration."""
    centre = reference.mean(axis=0)
    side = [rim_profile(cloud, centre, sectors, RIM_BAND) for cloud in (reference, shape)]
    found = deficit_peak(without_offset(side[0] - side[1]), threshold)
    if found is None and edge_threshold is not None:
        edge = [rim_profile(cloud, centre, sectors, EDGE_BAND, EDGE_PERCENTILE) for cloud in (reference, shape)]
        unseen = np.isnan(side[0]) | np.isnan(side[1])
        found = deficit_peak(np.where(unseen, np.nan_to_num(edge[0] - edge[1], nan=0.0), 0.0), edge_threshold)
    return found


def deficit_peak(deficit: np.ndarray, threshold: float) -> float | None:
    """The azimuth (rad) of the peak of a rim deficit (sectors,) smoothed over neighbouring
    sectors, refined to the centroid of the deficit over it and two sectors either side; None
    when the smoothed peak is not above ``threshold`` m."""
    sectors = len(deficit)
    smooth = (deficit + np.roll(deficit, 1) + np.roll(deficit, -1)) / 3
    peak = int(np.argmax(smooth))
    if not smooth[peak] > threshold:
        return None
    offsets = np.arange(-2, 3)
    weights = np.clip(deficit[(peak + offsets) % sectors], 0.0, None)
    shift = float(weights @ offsets / weights.sum()) if weights.sum() > 0 else 0.0
    return float((peak + shift + 0.5) * 2 * np.pi / sectors % (2 * np.pi) - np.pi)


def nearest_variance(target: np.ndarray, source: np.ndarray) -> float:
    """CPD's variance sigma^2 (m^2) of ``source`` (M, 3) where it lies on ``target`` (N, 3): the
    mean squared distance from each source point to its nearest target point over the 3
    dimensions (EM's fixed point when each point's correspondence is its nearest), at least
    (0.1 mm)^2 (CPD needs a positive variance; identical clouds have none)."""
    distances, _ = cKDTree(target).query(source)
    return max(float(np.mean(distances ** 2) / 3), 1e-8)


def turn_dent_onto(fit: Similarity, final: np.ndarray, initial: np.ndarray, wanted: float,
                   threshold: float) -> Similarity:
    """``fit`` (a rigid registration of the taught ``final`` cloud) turned about the vertical
    through its image's centroid so that the moved cloud's dent (against the taught ``initial``
    moved alike, so both were seen from the same cameras) lies at azimuth ``wanted`` (rad, as
    ``dent_azimuth``). A disc's CPD likelihood is nearly flat in yaw, and EM started at the
    dents' angle drifts 20-40 degrees to line up how the two clouds were sampled (two cameras'
    dense and sparse parts) instead of their dents; the dents fix the yaw, CPD the rest. ``fit``
    unchanged when the moved cloud shows no dent."""
    moved = fit(final)
    seen = dent_azimuth(moved, fit(initial), threshold)
    if seen is None:
        return fit
    turn = yaw_rotation(wanted - seen)
    pivot = moved.mean(axis=0)
    return Similarity(fit.scale, turn @ fit.rotation, turn @ (fit.translation - pivot) + pivot)


@dataclass(frozen=True)
class TeachLibraryConfig:
    """points: cloud points each registration uses at most (farthest-point subsets of larger
    clouds; a cloud needs MIN_CLOUD_POINTS). yaw_starts: rigid
    CPD restarts about the vertical, equally spaced, where no change locates a dent;
    change_threshold (m): a rim that lies this far inside the initial's is a dent (its azimuth
    starts the rigid registration of a taught shape onto the desired); edge_threshold (m): the
    same on the top face's edge, where the cameras miss the side (``dent_azimuth``).
    w: CPD's outlier weight (002's mu). beta, lamb: the non-rigid kernel width and smoothness
    weight (in CPD's normalised units: the target's RMS radius is 1, so beta 0.3 is a few cm on
    a 10 cm dough, local enough to move a dent).
    probe_radius (m): how near F's line the dent's points lie; probe_band: None, or the band of
    heights (fractions of the cloud's height range) where a dent is read beside the line's
    vertical plane instead (presses through a mould), and whose outer edge (EDGE_PERCENTILE)
    the entries' fits are then scored on. fixture: the object lies in a fixture that
    fixes its pose (dough-square-v0's mould), so every rigid registration (steps 1 and 2) is the
    identity: a rigid fit between shapes flattened by different amounts only shifts the press
    lines (by 1 mm there, which read as 1 mm of depth). register_initial: step 1 (off:
    the test's initial dough is taken to be the taught one, as 002). force_margin: how far (a
    fraction, [0, 0.99]) beyond the taught magnitudes a transferred force may go: between
    (1 - margin) x the weakest and (1 + margin) x the strongest, so never below 1 % of the
    weakest (a margin of 1 or more would allow no force, or a pull). shift_point: move the
    press point by the non-rigid field across the force too (step 3). depth_from: "field" (the
    taught depth moved by the non-rigid field) or "desired" (read on the desired cloud; step 3)."""

    points: int = 400
    yaw_starts: int = 12
    change_threshold: float = 0.0005
    edge_threshold: float = 0.002
    w: float = 0.05
    rigid_iterations: int = 60
    beta: float = 0.3
    lamb: float = 1.0
    nonrigid_iterations: int = 60
    probe_radius: float = 0.004
    probe_band: tuple[float, float] | None = None
    fixture: bool = False
    register_initial: bool = True
    force_margin: float = 0.15
    shift_point: bool = False
    depth_from: str = "field"

    def __post_init__(self) -> None:
        if self.depth_from not in ("field", "desired"):
            raise BadInput(f"model.depth_from must be 'field' or 'desired', got {self.depth_from!r}")
        for name in ("yaw_starts", "rigid_iterations", "nonrigid_iterations"):
            check_number(f"model.{name}", getattr(self, name), integer=True, at_least=1)
        check_number("model.points", self.points, integer=True, at_least=8)
        check_number("model.w", self.w, at_least=0, at_most=0.99)
        for name in ("probe_radius", "change_threshold", "edge_threshold"):
            check_number(f"model.{name}", getattr(self, name), above=0)
        for name in ("beta", "lamb"):
            check_parameter(f"model.{name}", getattr(self, name))
        check_number("model.force_margin", self.force_margin, at_least=0, at_most=0.99)
        if self.probe_band is not None:
            if len(self.probe_band) != 2:
                raise BadInput(f"model.probe_band must be (low, high) fractions, got {self.probe_band!r}")
            check_number("model.probe_band[0]", self.probe_band[0], at_least=0)
            check_number("model.probe_band[1]", self.probe_band[1], above=self.probe_band[0], at_most=1)


@dataclass(frozen=True)
class Taught:
    """One library entry: the sample, its registration subsets, each press's dent (heads (P, 3),
    depths (P,) m) and the azimuth where the presses changed it most (None when nothing changed)."""

    sample: TeachSample
    initial: np.ndarray
    final: np.ndarray
    heads: np.ndarray
    depths: np.ndarray
    changed: float | None


@dataclass(frozen=True)
class Transfer:
    """What one ``plan`` found: the chosen entry, every entry's rigid-fit rim difference (m; inf
    where its rim and the desired's share no seen sector, ``rim_difference``), the desired dent's
    azimuth (rad, None when none was seen), the desired cloud in the taught frame, the initial
    registration T0, the chosen entry's rigid registration and its non-rigid result (the moved
    cloud), the transferred depths (m) and the Forces planned (test frame), one per taught press."""

    chosen: int
    scores: tuple[float, ...]
    dent_azimuth: float | None
    desired: np.ndarray
    initial_registration: Similarity
    rigid: Similarity
    rigid_moved: np.ndarray
    nonrigid_moved: np.ndarray
    depths: tuple[float, ...]
    forces: tuple[Force, ...]


def merged_curve(depths: np.ndarray, forces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A force-depth curve from taught (depth m, magnitude N) pairs, ``depths`` (P,) and ``forces``
    (P,): (K,) the distinct depths ascending and (K,) the mean magnitude taught at each (pairs of
    one depth would make a segment of infinite slope)."""
    distinct, group = np.unique(depths, return_inverse=True)
    return distinct, np.bincount(group, weights=forces) / np.bincount(group)


def dent(final: np.ndarray, force: Force, radius: float,
         band: tuple[float, float] | None = None) -> tuple[np.ndarray, float]:
    """The dent's bottom (3,) and depth (m) on cloud ``final`` (N, 3) along the line of ``force``:
    the median advance along d of the points within ``radius`` of the line, between 5 mm behind
    the point and a quarter of the cloud's extent ahead of it (depth 0 and the point itself when
    no point is that near). With ``band`` (fractions of the cloud's height range): the points of
    that band within ``radius`` of the line's vertical plane, by their horizontal advance, the
    nearest (the 2nd percentile: the edge of the face a mould's plate flattened, seen from above
    where the plate hides the side; inside the edge by 2 % of the window, alike on every cloud);
    the bottom is then at the force's height."""
    d = force.direction
    rel = final - force.point
    if band is not None:
        z = final[:, 2]
        lo, hi = z.min() + np.multiply(band, np.ptp(z))
        d = np.array([d[0], d[1], 0.0]) / max(float(np.linalg.norm(d[:2])), 1e-12)
        rel = np.column_stack([rel[:, :2], np.zeros(len(rel))])[(z >= lo) & (z <= hi)]
    along = rel @ d
    across = np.linalg.norm(rel - np.outer(along, d), axis=1)
    reach = 0.25 * float(np.max(np.ptp(final, axis=0)))
    near = (across < radius) & (along > -0.005) & (along < reach)
    if not near.any():
        return force.point.copy(), 0.0
    depth = max(float(np.median(along[near]) if band is None else np.percentile(along[near], 2)), 0.0)
    return force.point + depth * d, depth


class TeachLibrary:
    """DeformationModel of 002: see the module docstring."""

    config_class = TeachLibraryConfig
    fits_exploration = False  # it learns from teaching: observe answers before any fit
    commands = False  # it plans forces for teach-transfer: no velocity command

    def __init__(self, cfg: TeachLibraryConfig | None = None) -> None:
        self.cfg = cfg or TeachLibraryConfig()
        self.entries: list[Taught] = []
        self.last: Transfer | None = None

    def _subset(self, name: str, points: np.ndarray) -> np.ndarray:
        """The points (at most cfg.points, 3) of cloud ``points`` (N, 3) m that a registration uses:
        a farthest-point subset of a larger cloud, a smaller one whole; BadInput naming ``name``
        unless it has at least MIN_CLOUD_POINTS finite points."""
        points = checked_points(points, f"teach-library {name}", minimum=MIN_CLOUD_POINTS)
        return points if len(points) <= self.cfg.points else farthest_point_subset(points, self.cfg.points)

    def _entry(self, k: int, sample: TeachSample) -> Taught:
        """The library entry of the ``k``-th taught ``sample``; BadInput unless its clouds are
        PointClouds of at least MIN_CLOUD_POINTS points."""
        for name in ("initial", "final"):
            if not isinstance(getattr(sample, name), PointCloud):
                raise BadInput(f"teach-library: sample {k}'s {name} must be a PointCloud, "
                               f"got {type(getattr(sample, name)).__name__}")
        initial = self._subset(f"sample {k}'s initial cloud", sample.initial.points)
        final = self._subset(f"sample {k}'s final cloud", sample.final.points)
        dents = [dent(sample.final.points, f, self.cfg.probe_radius, self.cfg.probe_band) for f in sample.forces]
        return Taught(sample, initial, final, np.array([h for h, _ in dents]), np.array([depth for _, depth in dents]),
                      dent_azimuth(final, initial, self.cfg.change_threshold))

    def teach(self, samples: list[TeachSample]) -> None:
        """Keep the taught samples (replacing any before) and read each press's dent; BadInput, the
        library unchanged, unless ``samples`` is a non-empty list (or tuple) of TeachSample whose
        clouds have the MIN_CLOUD_POINTS points ``plan`` needs."""
        if not isinstance(samples, list | tuple) or not samples:
            raise BadInput(f"teach-library: teach takes a non-empty list of TeachSample, got {type(samples).__name__}")
        wrong = [type(sample).__name__ for sample in samples if not isinstance(sample, TeachSample)]
        if wrong:
            raise BadInput(f"teach-library: teach takes TeachSamples, got {', '.join(wrong)}")
        self.entries = [self._entry(k, sample) for k, sample in enumerate(samples)]

    def force_for_depth(self, depth: float, press: int = 0) -> float:
        """Press ``press``'s taught force-depth curve at ``depth`` (m), in N: through the (depth,
        magnitude) pairs of the entries' presses of that index (``merged_curve``: the mean magnitude
        of pairs of one depth), linear between them, by the end segments beyond; where a single
        depth was taught, the mean magnitude scaled by depth / that depth (the mean itself where it
        is 0). Clipped to the taught magnitudes widened by ``force_margin``. BadInput for a depth
        that is not a finite number, or a press no entry has."""
        check_number("teach-library depth", depth)
        check_number("teach-library press", press, integer=True, at_least=0)
        taught = [e for e in self.entries if len(e.depths) > press]
        if not taught:
            raise BadInput(f"teach-library: no taught entry has a press {press}")
        forces = np.array([e.sample.forces[press].magnitude for e in taught])
        lo, hi = forces.min() * (1 - self.cfg.force_margin), forces.max() * (1 + self.cfg.force_margin)
        depths, forces = merged_curve(np.array([e.depths[press] for e in taught]), forces)
        if len(depths) < 2:  # one depth taught: proportional to it
            f = forces[0] * depth / depths[0] if depths[0] > 0 else forces[0]
        elif depth <= depths[0] or depth >= depths[-1]:
            i = (0, 1) if depth <= depths[0] else (-2, -1)
            slope = (forces[i[1]] - forces[i[0]]) / (depths[i[1]] - depths[i[0]])
            f = forces[i[0]] + slope * (depth - depths[i[0]])
        else:
            f = float(np.interp(depth, depths, forces))
        return float(np.clip(f, lo, hi))

    def plan(self, initial: np.ndarray, desired: np.ndarray) -> list[Force]:
        """The forces to apply in order to the test's ``initial`` cloud (N, 3) for the ``desired``
        one (M, 3), world frame; NotFitted before ``teach``, BadInput for a cloud of fewer than
        MIN_CLOUD_POINTS points, PlanFailed when no entry's rim can be compared with the desired's."""
        if not self.entries:
            raise NotFitted("teach-library: nothing taught yet (the task has no teaching)")
        c = self.cfg
        whole = as_array("teach-library desired cloud", desired, (None, 3), finite=True)
        initial, desired = self._subset("initial cloud", initial), self._subset("desired cloud", desired)
        spread = [2 * np.pi * k / c.yaw_starts for k in range(c.yaw_starts)]
        t0 = Similarity.identity()
        reference = self.entries[0].initial
        if c.register_initial and not c.fixture:
            t0, _ = rigid_multistart(initial, reference, spread, c.w, True, c.rigid_iterations)
        desired_ref = t0.inverse(desired)
        wanted = dent_azimuth(desired_ref, reference, c.change_threshold, c.edge_threshold)
        fits = []
        for e in self.entries:
            if c.fixture:
                fits.append((Similarity.identity(), nearest_variance(desired_ref, e.final)))
            elif wanted is not None and e.changed is not None:
                fit, residual = rigid_multistart(desired_ref, e.final, [wanted - e.changed], c.w, False,
                                                 c.rigid_iterations)
                fits.append((turn_dent_onto(fit, e.final, e.initial, wanted, c.change_threshold), residual))
            else:
                fits.append(rigid_multistart(desired_ref, e.final, spread, c.w, False, c.rigid_iterations))
        centre = reference.mean(axis=0)
        band, percentile = (RIM_BAND, 50.0) if c.probe_band is None else (c.probe_band, EDGE_PERCENTILE)

        def rim(cloud: np.ndarray) -> np.ndarray:
            return rim_profile(cloud, centre, RIM_SECTORS, band, percentile)

        wanted_rim = rim(desired_ref)
        scores = tuple(rim_difference(rim(fit(e.final)), wanted_rim) for (fit, _), e in zip(fits, self.entries))
        if not np.isfinite(min(scores)):
            raise PlanFailed("teach-library: no taught entry can be scored: none shows its rim in any of the "
                             f"{RIM_SECTORS} azimuth sectors where the desired cloud shows its own")
        k = int(np.argmin(scores))
        entry, (rigid, residual) = self.entries[k], fits[k]
        moved = rigid(entry.final)
        # from the rigid fit's variance (a fixture's: ``nearest_variance``): started at CPD's
        # default (the clouds' whole spread) the field slides points along the surface by
        # centimetres even between identical clouds
        field = nonrigid_cpd(desired_ref, moved, beta=c.beta, lamb=c.lamb, w=c.w, max_iterations=c.nonrigid_iterations,
                             sigma2=residual)
        heads = rigid(entry.heads)
        shifts = field.warp(heads) - heads
        whole_ref = t0.inverse(whole) if c.depth_from == "desired" else None
        depths, planned = [], []
        for press, (force, shift) in enumerate(zip(entry.sample.forces, shifts)):
            taught = map_force(force, rigid)
            along = float(shift @ taught.direction)
            if whole_ref is not None:
                depths.append(dent(whole_ref, taught, c.probe_radius, c.probe_band)[1])
            else:
                depths.append(float(entry.depths[press] + along))
            point = taught.point + shift - along * taught.direction if c.shift_point else taught.point
            planned.append(map_force(Force(point, taught.direction, self.force_for_depth(depths[-1], press)), t0))
        self.last = Transfer(k, scores, wanted, desired_ref, t0, rigid, moved, field.moved, tuple(depths),
                             tuple(planned))
        return planned

    # --- the DeformationModel protocol ---------------------------------------------------------
    def fit(self, batch: ExplorationBatch) -> None:
        """Nothing to fit from an exploration (the library learns from teaching); BadInput for
        anything but an ExplorationBatch."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"teach-library: fit takes an ExplorationBatch, got {type(batch).__name__}")

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Nothing to learn online (``fits_exploration`` False: the loop may call this unfitted)."""

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        raise StagesMismatch("teach-library plans forces (teach-transfer controller); it has no velocity command")
