"""A scrubbable rerun recording of an episode (needs ``pip install rerun-sdk``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shapeservo.extras import require
from shapeservo.metrics import feature_error_name
from shapeservo.types import EpisodeLog


def log_episode(log: EpisodeLog, path: Path, name: str = "shapeservo") -> Path:
    """Write ``path`` (.rrd): feature points and goal in 3-D, errors and commands as scalars."""
    require("--rerun", "rerun")
    import rerun as rr

    rec = rr.RecordingStream(application_id="shapeservo", recording_id=name)
    rec.save(str(path))
    points3 = log.feature_point_dim == 3
    if points3:
        rec.log("world/goal", rr.Points3D(log.s_goal.reshape(-1, 3), colors=[0, 200, 0], radii=0.004),
                static=True)
    errors = log.feature_error  # computed once: a cloud feature's is a Chamfer distance per tick
    for i, t in enumerate(log.t):
        rec.set_time("servo", duration=float(t))
        if points3 and np.all(np.isfinite(log.s[i])):
            rec.log("world/feature", rr.Points3D(log.s[i].reshape(-1, 3), colors=[220, 80, 20], radii=0.004))
        rec.log(f"error/{feature_error_name(log)}", rr.Scalars(float(errors[i])))
        rec.log("error/ground_truth_m", rr.Scalars(float(log.gt_error[i])))
        rec.log("command/u", rr.Scalars(log.u[i]))
    rec.flush()
    return path
