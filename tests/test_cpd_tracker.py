"""The CPD tracker: a correspondence-consistent reference on a moving, resampled sheet; bad clouds
and a lost object are typed errors that lose nothing."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, TrackLost
from shapeservo.tracking.cpd_tracker import CPDTracker, CPDTrackerConfig
from shapeservo.types import PointCloud
from tests.test_keypoints import FRAMES, motion, moved, random_uv, sheet


def test_the_reference_follows_a_rigidly_moving_resampled_sheet(rng):
    tracker = CPDTracker()
    tracker.reset(PointCloud(sheet(random_uv(rng)), stamp=0.0))
    reference = tracker.reference
    assert len(reference) == CPDTrackerConfig().points
    errors = []
    for i in range(1, FRAMES, 3):
        out = tracker(PointCloud(moved(motion(i), sheet(random_uv(rng))), stamp=0.1 * i))
        assert out.stamp == 0.1 * i and out.frame == "world" and len(out) == len(reference)
        errors.append(np.linalg.norm(out.points - moved(motion(i), reference), axis=1))
    errors = np.array(errors)
    # point i stays the same material point: measured on four samplings mean 3.3-3.6 mm, max 9-11 mm
    # (the edge points of a 20 x 10 cm sheet wander along it most)
    assert errors.mean() < 5e-3 and errors.max() < 15e-3, (errors.mean(), errors.max())


def test_bad_clouds_and_a_lost_object_are_typed_errors_and_the_last_answer_stands(rng):
    tracker = CPDTracker()
    with pytest.raises(BadInput, match="no reference"):
        tracker.track(sheet(random_uv(rng)), 0.0)
    with pytest.raises(BadInput, match="distinct"):
        tracker.reset(np.ones((50, 3)))
    start = sheet(random_uv(rng))
    tracker.reset(start)
    for points in (np.zeros((0, 3)), np.full((40, 3), np.nan), np.zeros((40, 2))):
        with pytest.raises(BadInput):
            tracker.track(points, 0.1)
    first = tracker.track(moved(motion(1), sheet(random_uv(rng))), 0.1).points
    with pytest.raises(BadInput, match="lost track"):
        tracker.track(start + 1.0, 0.2)  # the object a metre away
    with pytest.raises(TrackLost, match="most of the object is gone"):
        tracker.track(np.eye(4, 3), 0.25)  # four points: any registration onto them would pass the distance test
    with pytest.raises(TrackLost, match="most of the object is gone"):
        tracker.track(moved(motion(2), sheet(random_uv(rng)))[:15] * 3.0 + 0.3, 0.25)
    with pytest.raises(BadInput, match="stamp"):
        tracker.track(moved(motion(2), sheet(random_uv(rng))), float("nan"))
    again = tracker.track(moved(motion(2), sheet(random_uv(rng))), 0.3).points
    assert np.mean(np.linalg.norm(again - moved(motion(2), tracker.reference), axis=1)) < 5e-3
    assert np.mean(np.linalg.norm(first - moved(motion(1), tracker.reference), axis=1)) < 5e-3


@pytest.mark.parametrize("field, value", [("points", 3), ("voxel", 0.0), ("w", 1.0), ("rank", 0), ("iterations", 0),
                                          ("step", -1.0), ("min_share", 1.5)])
def test_bad_configs_are_refused(field, value):
    with pytest.raises(BadInput, match=field):
        CPDTrackerConfig(**{field: value})
