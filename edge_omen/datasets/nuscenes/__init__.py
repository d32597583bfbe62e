"""nuScenes-format data in and out of edge-omen (docs/nuscenes.md).

Read in this order:
- `classes`: nuScenes categories <-> the project's classes (the paper's seven; others dropped);
- `tables`: the v1.0 JSON tables, read with the standard library (no devkit needed to import);
- `frames`: box, pose, calibration and visibility conventions between the two worlds;
- `velocity`: the devkit's `box_velocity`, on the tables;
- `images`: resizing and cropping camera images with their intrinsics;
- `importer`: one scene -> one sequence, resumable per scene;
- `official`: nuScenes' own train/val/test scene lists; `splits`: the paper's class-incremental splits
  (a step's sequences are written by `edge_omen.datasets.relabel`);
- `exporter`: sequences -> a nuScenes-format dataset the devkit loads; `submission`: predictions ->
  nuScenes result files;
- `devkit` (runs `devkit_runner.py` with the devkit's own Python), `check` (the devkit's reading of an
  export against the sequences) and `parity` (project metrics vs the devkit's on the same data).

The main package never imports the devkit: `devkit_runner.py` is executed by the interpreter of its own
virtual environment (`make nuscenes-env`) and talks JSON.
"""
