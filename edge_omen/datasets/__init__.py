"""Converters between edge-omen sequences and public driving datasets (nuScenes: `datasets.nuscenes`).

Datasets become ordinary sequence files (storage/sequence.md) with `source = "import"`, so everything
downstream (training, evaluation, packs) works on them unchanged.
"""
