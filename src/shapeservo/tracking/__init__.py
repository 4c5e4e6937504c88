"""Tracking: registration of clouds over time (CPD, 002 III), for perception that survives occlusion."""

from __future__ import annotations

from typing import Protocol

from shapeservo.types import PointCloud


class Tracker(Protocol):
    """The loop's optional stage between Perception and Feature (docs/architecture.md).

    ``reset(cloud)`` takes a sequence's first cloud as the reference; ``__call__(cloud)`` answers
    every cloud of the sequence with one in which the parts the camera no longer sees are kept
    where the tracker infers them. ``cpd`` answers correspondence-consistently (point i is the same
    material point in every answer); ``graph-tsdf`` answers the completed surface, whose points are
    not (it suits whole-cloud features). Both raise BadInput on an unusable cloud, and ``__call__`` raises
    TrackLost (a BadInput) when the registration has lost the object: the loop then sends a zero
    command and starts the tracker over on the next cloud.
    """

    def reset(self, cloud: PointCloud) -> None: ...

    def __call__(self, cloud: PointCloud) -> PointCloud: ...
