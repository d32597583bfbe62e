"""The paper's metrics, computed exactly (numpy + scipy only); docs/metrics.md is the reference.

One idea per module:
    classes      av2's categories and class speeds, the project <-> av2 class map, detection ranges
    layout       av2's GT and prediction layouts: validation (errors name log, frame, agent, field), flattening
    profiles     static / linear / non-linear, and the tolerance scalar (horizon or time scaling)
    matching     greedy matching by score on centre distance, vectorised over frames
    ap           101-point AP (av2) and the nuScenes AP formula
    forecast     mAP_f, ADE, FDE with av2 0.3.6 semantics       forecast_map(gt, preds, ForecastSettings())
    epa          EPA (ViP3D), unclamped by default            epa(gt, preds, EpaSettings())
    detection    nuScenes-style detection AP                  detection_ap(gt, preds)
    tracking     AMOTA (nuScenes devkit + motmetrics)          amota(gt, preds)
    forgetting   accuracy matrix and FPP                      AccuracyMatrix.from_steps(...).fpp(base)
    tables       Markdown tables shaped like the paper's Table I and Table IV
    evaluate     sequences + Predictions -> every metric     evaluate_sequences(paths, predictions, classes)

Import from the modules (this package imports nothing itself, so the metrics load without the sequence
reader's dependencies, e.g. next to av2 in a comparison venv).
"""
