"""pwfc end-to-end simulator of the Keck II adaptive-optics loop with its pyramid WFS.

Python API (``e2e/api.py``): ``e2e.load_config``, ``e2e.validate``, ``e2e.simulate``,
``e2e.observe``, ``e2e.run_campaign``, ``e2e.predict``, ``e2e.calibrate_sky``.

Data flow (one way): config -> system (pupil, atmosphere, DM, WFS, calibration) -> loop
(telemetry) -> science frames -> files -> pipelines -> tables and figures.
"""
__version__ = "0.1.0"

#: the Python API (``e2e/api.py``), imported on first use so ``import e2e`` stays light
__all__ = ["load_config", "validate", "simulate", "observe", "run_campaign", "predict", "calibrate_sky", "Run"]


def __getattr__(name: str):
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'e2e' has no attribute {name!r}")
