"""Multi-sensor driving worlds on highway-env, as TorchRL environments.

Installed as ``torchrl_stitch.envs``. Nothing here knows about perception models.
"""

from .domains import DOMAINS, Domain, Palette, Rendering, World, get_domain
from .driving_env import (
    ACTIONS,
    EGO_DRIVERS,
    INFO_DTYPES,
    ROUTE_KEY,
    DrivingEnv,
    make_env,
    route_state,
)
from .raster import BEV_CLASSES
from .scenarios import (
    EVAL_ROUTES,
    ROUTES,
    SCENARIOS,
    TRAIN_ROUTE_LIMIT,
    Scenario,
    get_scenario,
    train_routes,
)
from .sensors import BOX_FIELDS, LabelConfig
from .suites import MODALITIES, SUITES, Camera, Lidar, Suite, get_suite

__all__ = [
    "ACTIONS",
    "BEV_CLASSES",
    "BOX_FIELDS",
    "DOMAINS",
    "EGO_DRIVERS",
    "EVAL_ROUTES",
    "INFO_DTYPES",
    "MODALITIES",
    "ROUTES",
    "ROUTE_KEY",
    "SCENARIOS",
    "SUITES",
    "TRAIN_ROUTE_LIMIT",
    "Camera",
    "Domain",
    "DrivingEnv",
    "LabelConfig",
    "Lidar",
    "Palette",
    "Rendering",
    "Scenario",
    "Suite",
    "World",
    "get_domain",
    "get_scenario",
    "get_suite",
    "make_env",
    "route_state",
    "train_routes",
]
