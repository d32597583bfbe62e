"""Average precision from a ranked list of TP/FP decisions: av2's 101-point rule and nuScenes' formula."""

from __future__ import annotations

import numpy as np

NUM_RECALL_SAMPLES = 101


def precision_recall(tp: np.ndarray, fp: np.ndarray, num_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative precision and recall of decisions in rank order (tp, fp: (M,) bool)."""
    ctp = np.cumsum(tp).astype(float)
    cfp = np.cumsum(fp).astype(float)
    return ctp / (cfp + ctp), ctp / float(num_gt)


def interpolated_precision(tp: np.ndarray, fp: np.ndarray, num_gt: int) -> np.ndarray:
    """Precision at recall 0, 0.01, ..., 1 by linear interpolation, 0 beyond the last recall reached
    (`np.interp(..., right=0)`; no precision envelope). Needs num_gt > 0 and at least one decision."""
    prec, rec = precision_recall(tp, fp, num_gt)
    return np.interp(np.linspace(0, 1, NUM_RECALL_SAMPLES), rec, prec, right=0)


def av2_ap(tp: np.ndarray, fp: np.ndarray, num_gt: int) -> float:
    """av2 forecasting AP: the mean of the 101 interpolated precisions. nan without GT, 0 without a TP."""
    if num_gt == 0:
        return float("nan")
    if not np.any(tp):
        return 0.0
    return float(np.mean(interpolated_precision(tp, fp, num_gt)))


def nuscenes_ap(tp: np.ndarray, fp: np.ndarray, num_gt: int, min_recall: float = 0.1,
                min_precision: float = 0.1) -> float:
    """nuScenes detection AP (devkit `calc_ap`): drop the interpolated points at recall <= min_recall,
    then mean(max(p - min_precision, 0)) / (1 - min_precision). nan without GT, 0 without a TP."""
    if num_gt == 0:
        return float("nan")
    if not np.any(tp):
        return 0.0
    prec = interpolated_precision(tp, fp, num_gt)[round(100 * min_recall) + 1:]
    prec = np.maximum(prec - min_precision, 0.0)
    return float(np.mean(prec)) / (1.0 - min_precision)
