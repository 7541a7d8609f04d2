"""Synthetic oblique stereo pairs with exact truth: ``stereo synth``.

One concept a module: :mod:`~stereo.synth.noise` (band-limited random
fields), :mod:`~stereo.synth.terrain` (heightfields: hills, mountain,
urban), :mod:`~stereo.synth.texture` (the orthoimage and its mip-mapped
sampling), :mod:`~stereo.synth.cameras` (general oblique 3x4 cameras and the
rig), :mod:`~stereo.synth.raycast` (first ray hits, with occlusion),
:mod:`~stereo.synth.visibility` (what a camera truly sees, overlap),
:mod:`~stereo.synth.radiometry` (the sensor), :mod:`~stereo.synth.control`
(GCPs and tie points) and :mod:`~stereo.synth.scene` (a whole pair, written
as a pair folder with ``truth/``).
"""

from stereo.synth.raycast import RayCaster, camera_rays
from stereo.synth.scene import (
    SyntheticPair,
    SynthSpec,
    render_pair,
    synthesize,
    write_synthetic_pair,
)
from stereo.synth.terrain import KINDS, Heightfield, Terrain, make_terrain

__all__ = [
    "KINDS",
    "Heightfield",
    "RayCaster",
    "SynthSpec",
    "SyntheticPair",
    "Terrain",
    "camera_rays",
    "make_terrain",
    "render_pair",
    "synthesize",
    "write_synthetic_pair",
]
