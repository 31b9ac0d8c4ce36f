"""Classical planners (the baselines): frontier detection and grid paths, a path-following
navigator, nearest-frontier and coordinated cost-utility waypoint planners, and the
hierarchical controller that combines a planner with a navigator."""

from .controller import CONTROLLERS, HierarchicalController, make_controller, make_planner
from .frontier import FrontierParams, NearestFrontierPlanner
from .grid import GridParams
from .navigation import NavParams, PathNavigator
from .utility import UtilityParams, UtilityPlanner

__all__ = [
    "CONTROLLERS",
    "HierarchicalController",
    "make_controller",
    "make_planner",
    "FrontierParams",
    "NearestFrontierPlanner",
    "GridParams",
    "NavParams",
    "PathNavigator",
    "UtilityParams",
    "UtilityPlanner",
]
