"""Multi-sensor driving worlds on highway-env, as TorchRL environments.

Installed as ``torchrl_stitch.envs``. Nothing here knows about perception models. Names load
on first use, so importing a light part (the suites, the BEV classes, the privileged state)
does not import highway-env or pygame.
"""

from importlib import import_module

_NAMES = {
    ".domains": ("DOMAINS", "Domain", "Palette", "Rendering", "World", "get_domain"),
    ".driving_env": (
        "ACTIONS",
        "EGO_DRIVERS",
        "INFO_DTYPES",
        "ROUTE_KEY",
        "DrivingEnv",
        "action_spec_for",
        "make_env",
        "route_state",
    ),
    ".raster": ("BEV_CLASSES",),
    ".scenarios": (
        "EVAL_ROUTES",
        "ROUTES",
        "SCENARIOS",
        "TRAIN_ROUTE_LIMIT",
        "VALIDATION_ROUTES",
        "Scenario",
        "get_scenario",
        "routes_digest",
        "train_routes",
        "vary_scenario",
    ),
    ".sensors": ("BOX_FIELDS", "LabelConfig"),
    ".suites": ("MODALITIES", "SUITES", "Camera", "Lidar", "Suite", "get_suite"),
}
_WHERE = {name: module for module, names in _NAMES.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(_WHERE[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
