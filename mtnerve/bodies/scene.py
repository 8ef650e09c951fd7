"""The look of a generated body's scene, as MJCF text: visual alone, no physics.

The same look as the five walker files (``morphologies/Walker-*.xml``): a gradient sky, a checkered
floor of 0.5 m squares so that a render shows the body move over the ground, a headlight, a soft
directional light without shadows and a spotlight that follows the body (``mode="trackcom"``) and
casts its shadow. None of it enters the physics: textures, materials, ``<visual>`` settings and
lights compile into MuJoCo's rendering arrays alone (``tests/test_render_scene.py`` checks that the
model without them steps to the same bits).
"""

from __future__ import annotations

# Goes after <option>: the <visual> settings and the sky and floor textures.
VISUAL_AND_ASSETS = (
    "  <visual>\n"
    '    <global offwidth="1280" offheight="960"/>\n'
    '    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>\n'
    '    <map haze="0.3"/>\n'
    '    <rgba haze="0.15 0.25 0.35 1"/>\n'
    "  </visual>\n"
    "  <asset>\n"
    '    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="64" height="384"/>\n'
    '    <texture name="checker" type="2d" builtin="checker" rgb1="0.1 0.2 0.3" rgb2="0.2 0.3 0.4"'
    ' width="128" height="128" mark="edge" markrgb="0.8 0.8 0.8"/>\n'
    '    <material name="floor" texture="checker" texrepeat="1 1" texuniform="true" reflectance="0.2"/>\n'
    "  </asset>\n"
)

# The floor geom's attributes that give it the checkered look (white: a geom's own colour, the defaults'
# one included, would tint the texture).
FLOOR_MATERIAL = 'rgba="1 1 1 1" material="floor"'

# Goes in <worldbody>: a directional light from the camera's side and above, without shadows.
SUN = '<light name="sun" pos="0 0 5" dir="0 0.5 -1" directional="true" diffuse="0.5 0.5 0.5" castshadow="false"/>'

# Goes in the root body: a spotlight above the camera's side that follows the body and casts its shadow.
SPOT = '<light name="spot" mode="trackcom" pos="0 -2 4" dir="0 0.45 -0.9" diffuse="0.6 0.6 0.6" cutoff="60"/>'
