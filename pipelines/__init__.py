"""Post-processing of ADI cubes and AO telemetry (VIP based); reads files, so it works on real data.

Python API: ``pipelines.contrast_gain(dataset_dir)`` (both halves' curves, the gain and its
intervals), ``pipelines.build_report(dataset_dir)`` (every table and figure of ``pwfc report``),
``pipelines.contrast_curve(cube, angles, psf, ...)`` (one cube, VIP's curve),
``pipelines.measure_sky(telemetry)`` (frozen-flow layers, frozen share and r0 of POL telemetry).
"""
_API = {"contrast_gain": "report", "build_report": "report", "contrast_curve": "contrast",
        "measure_sky": "sky_estimate"}
__all__ = list(_API)


def __getattr__(name: str):  # imported on first use: VIP takes seconds to import
    if name in _API:
        import importlib

        module = importlib.import_module(f"{__name__}.{_API[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'pipelines' has no attribute {name!r}")
