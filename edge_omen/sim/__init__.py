"""The simulated surround-camera driving world: edge-omen's default data, with perfect ground truth.

`scene.sample_world` builds a steppable `world.World`; `render.Renderer` turns its states into images,
masks and visibility; `generate` writes sequences; `vehicle_can` encodes the ego's CAN bus. See
docs/sim.md for the world, the presets and the version policy.
"""

# Bump whenever the same seed would produce different bytes: the world, its sampling, rendering,
# encoding or what is written. Every sequence records it; artifacts trained on the world record it too.
SIM_VERSION = "1.1"
# The versions whose single camera images are drawn as this one's (renderer, looks, classes, scenes as
# sampled): they differ only in how the agents move. A model of one image (the segmenter) trained on any
# of them fits this world; a model of motion (the forecaster) is retrained. docs/sim.md, "Versions".
SAME_IMAGES = ("1.0", "1.1")
