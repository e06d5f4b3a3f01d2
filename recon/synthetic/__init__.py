"""Synthetic RGB-D sequences with exact ground truth: a textured room seen by a looping camera, optionally with
people and boxes walking through it. The room and its ray casting are in ``scene``, the procedural textures in
``texture``, the moving objects (shapes and paths) in ``moving``, the sequence (settings, camera path, depth noise,
rendering, surface samples, writing as a TUM folder) in ``render``; stress versions of real recordings (a fast
camera roll, motion blur, people walking through) in ``stress``. The names callers use are re-exported here.
"""

from recon.synthetic.moving import MovingObject, make_moving_objects
from recon.synthetic.render import (
    DEFAULT_INTRINSICS,
    SyntheticConfig,
    SyntheticSequence,
    camera_path,
    render_sequence,
    sample_surface,
    write_synthetic,
)
from recon.synthetic.scene import ROOM_SIZE, SyntheticScene, make_scene
from recon.synthetic.stress import motion_blurred_sequence, roll_schedule, rolled_sequence, walkers_sequence

__all__ = [
    "DEFAULT_INTRINSICS",
    "ROOM_SIZE",
    "MovingObject",
    "SyntheticConfig",
    "SyntheticScene",
    "SyntheticSequence",
    "camera_path",
    "make_moving_objects",
    "make_scene",
    "motion_blurred_sequence",
    "render_sequence",
    "roll_schedule",
    "rolled_sequence",
    "sample_surface",
    "walkers_sequence",
    "write_synthetic",
]
