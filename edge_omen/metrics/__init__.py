"""The paper's metrics, computed exactly: forecasting mAP with av2's semantics, EPA, detection AP, AMOTA,
forgetting, and the report tables. numpy + scipy only; docs/metrics.md is the reference.

One idea per module: `classes` (names and class speeds), `layout` (av2's file layouts), `profiles`,
`matching`, `ap`, `forecast` (mAP_f), and the rest as they are added.
"""
