"""edge-omen: on-vehicle class-incremental motion forecasting (OMEN)."""

__version__ = "0.1.0"
