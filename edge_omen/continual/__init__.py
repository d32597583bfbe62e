"""The OMEN incremental step (spec/method.md), one idea per module, composed in order by `step.run_step`:

    proposals  old model over each new sequence -> proposals above theta, futures from future detections
    masks      where instance masks come from: the segmenter, or precomputed `.npz` files (docs/continual.md)
    voting     3D->2D keypoint voting: accept / weight 0 / skip, masks consumed in descending confidence
    labelsets  proposals + decisions -> a label set with its provenance (the store's format)
    trainer    stage 1 (detection, new data) and stage 2 (everything, 25 % replay), stoppable and resumable
    mixing     the stage-2 sampler that draws replay clips for a fixed share of the samples
    distill    LwF: distillation on the student's predictions matched to the teacher's proposals
    queries    motion queries of labelled objects (Hungarian matching) and per-frame image features
    replay     buffer selection: SS / STD / MAD scores, random, label distribution, image diversity; quotas
    buffer     the replay buffer's entries and manifest file
    methods    the table of methods (OMEN and every baseline) and what each switches on
    quality    the filter's precision against simulated ground truth (FP zero-weighted, TP kept)
    step       StepSpec -> run_step -> StepResult: the one entry point (daemon and `edge-omen step`)
"""
