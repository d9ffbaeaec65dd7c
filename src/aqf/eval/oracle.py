"""The oracle of closed-loop evaluation: at any state, what the expert would do next and how the
labeler describes it — the same expert replanning and rule labeler that made the training labels.

Its instruction is the *given* instruction of the given-instructions mode, and its direction is
the reference of the instruction-direction metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.data.chunks import ActionChunk
from aqf.data.configuration_data import DataConfig
from aqf.data.grammar import DirectionContext, Instruction
from aqf.data.labeler import LabelInput, make_labeler
from aqf.data.landmarks import VisibleObject, view_landmarks, visible_objects
from aqf.data.samples import expert_chunk
from aqf.errors import UnreachableGoalError
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.robot import Pose
from aqf.sim.world import World


@dataclass
class OracleLabel:
    """The oracle's view of one state. ``direction`` is the label's resolved direction."""

    text: str
    instruction: Instruction
    direction: str
    chunk: ActionChunk
    visible: list[VisibleObject]
    context: DirectionContext


class Oracle:
    """Labels states with the expert's next chunk and the configured labeler: ``sim`` (camera, robot,
    expert planner) and ``data`` (labeler, motion vocabulary, chunk horizon) are the settings the
    training data was made with."""

    def __init__(self, sim: SimConfig, data: DataConfig) -> None:
        self.sim, self.data = sim, data
        self.labeler = make_labeler(data.labeler, data.motion)
        cam = sim.camera
        self.min_pixels = max(1, int(data.labeler.min_pixel_frac * cam.width * cam.height))

    def visible(self, world: World, pose: Pose) -> list[VisibleObject]:
        ds = self.data.labeler.segmentation_downscale
        seg = world.renderer().segmentation(pose.x, pose.y, pose.yaw, ds)
        return visible_objects(seg, world.scene, pose, self.min_pixels, ds)

    def context(self, world: World, pose: Pose, visible: list[VisibleObject]) -> DirectionContext:
        """Landmarks for resolving object-template directions at ``pose``."""
        return DirectionContext(view_landmarks(world.scene, pose, visible), self.data.motion)

    def label(
        self, world: World, pose: Pose, category: str, task: str, start_distance: float, rng: np.random.Generator
    ) -> OracleLabel | None:
        """The oracle at ``pose``; None when no goal view point is reachable from there."""
        try:
            chunk = expert_chunk(world, pose, category, self.sim, self.data.sampling.horizon, start_distance)
        except UnreachableGoalError:
            return None
        vis = self.visible(world, pose)
        lab = self.labeler.label(
            LabelInput(
                chunk,
                pose,
                category,
                task,
                vis,
                world.scene,
                self.sim.robot.radius,
                at_goal=world.is_success(category, pose.xy),
            ),
            rng,
        )
        return OracleLabel(
            lab.text, lab.instruction, lab.direction or lab.motion.direction, chunk, vis, self.context(world, pose, vis)
        )
