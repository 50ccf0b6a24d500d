"""nftorch: ground-assisted aircraft conflict resolution in PyTorch.

Dipolar navigation functions keep aircraft apart on board (short term); a ground MPC chooses their
intermediate goals every T minutes with a simulated-annealing sampler over batched rollouts (mid
term). Chaloulos, Roussos, Lygeros, Kyriakopoulos, AIAA GNC 2008.

The public surface is small::

    from nftorch import MPCPlanner, MPCConfig, resolve_scenario, simulate
    result = MPCPlanner(MPCConfig(cost="distance", samples=300, seed=0)).run(resolve_scenario("paper3"))
"""

from .errors import CheckpointError, ConfigError, NFTorchError, NumericalError, ScenarioError
from .goals import GoalDomain
from .physics.control import CONTROL_LAWS, ControlGains, register_control_law
from .physics.field import FieldParams
from .planner import MPCConfig, MPCPlanner, Plan, PlanInfo, RunResult
from .costs import COSTS, register_cost
from . import learned_proposal as _learned_proposal  # noqa: F401 - registers the ".pt" proposal loader
from .physics import backup as _backup  # noqa: F401 - registers the "dnf-mvp" and "dnf-mvp-resume" control laws (on-board MVP backup)
from .proposals import PROPOSALS, register_proposal
from .sampler import AnnealingSchedule, annealing_sampler
from .scenario import Aircraft, Scenario, load_scenario, paper3, paper6, random_encounter, resolve_scenario, ring
from .simulation import ModelConfig, SimulationResult, simulate

__version__ = "0.1.0"

__all__ = [
    "MPCPlanner", "MPCConfig", "Plan", "PlanInfo", "RunResult",
    "Scenario", "Aircraft", "load_scenario", "resolve_scenario", "paper3", "paper6", "ring", "random_encounter",
    "simulate", "SimulationResult", "ModelConfig", "FieldParams", "ControlGains", "GoalDomain",
    "AnnealingSchedule", "annealing_sampler", "COSTS", "register_cost", "CONTROL_LAWS", "register_control_law",
    "PROPOSALS", "register_proposal",
    "NFTorchError", "ScenarioError", "ConfigError", "NumericalError", "CheckpointError",
]
