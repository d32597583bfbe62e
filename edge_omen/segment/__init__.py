"""The open-vocabulary segmenter: YOLO-seg ONNX runtime (both Ultralytics layouts) and the simulated world's own model.

Vehicle side (no torch): onnx_meta -> yolo -> letterbox -> runtime -> decode -> segmenter (`OnnxSegmenter`,
`Segmentation`, `Instance`), with selftest checking the chosen runtime at start-up. Training side
(torch): net, export, and the training of the simulated-world segmenter. See docs/segmenter.md.
"""
