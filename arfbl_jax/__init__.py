"""arfbl-jax: differentiable, batched simulation of FBL / RFBL / ARFBL (and baselines) trajectory
tracking for robot manipulators (Abdelwahab et al., "Adaptive Robust Controller for
handling Unknown Uncertainty of Robotic Manipulators")."""

import jax

# Control experiments need float64 (tolerances of 1e-8 in the tests, stiff switching).
jax.config.update("jax_enable_x64", True)

from .controllers._adaptive import SlotineLi as SlotineLi
from .controllers._adaptive import christoffel_torque as christoffel_torque
from .controllers._adaptive import coriolis_matrix as coriolis_matrix
from .controllers._adaptive import regressor as regressor
from .controllers._bounds import BoundsGrid as BoundsGrid
from .controllers._bounds import RobustBounds as RobustBounds
from .controllers._bounds import robust_bounds as robust_bounds
from .controllers._controllers import ARFBL as ARFBL
from .controllers._controllers import FBL as FBL
from .controllers._controllers import GPRFBL as GPRFBL
from .controllers._controllers import RFBL as RFBL
from .controllers._controllers import AbstractController as AbstractController
from .controllers._controllers import AbstractRobustFBL as AbstractRobustFBL
from .controllers._controllers import Gains as Gains
from .controllers._controllers import Response as Response
from .controllers._controllers import Signals as Signals
from .controllers._controllers import SlidingMode as SlidingMode
from .controllers._controllers import Slopes as Slopes
from .controllers._controllers import StepPlan as StepPlan
from .controllers._controllers import Surfaces as Surfaces
from .controllers._controllers import Switching as Switching
from .controllers._controllers import rfbl_rho_limit as rfbl_rho_limit
from .controllers._registry import ControllerEntry as ControllerEntry
from .controllers._registry import Option as Option
from .controllers._registry import Param as Param
from .controllers._registry import register_controller as register_controller
from .controllers._registry import registered_controllers as registered_controllers
from .controllers._registry import unregister_controller as unregister_controller
from .controllers._residual import ResidualPolicy as ResidualPolicy
from .controllers._residual import SurrogateGradient as SurrogateGradient
from .controllers._residual import WithResidual as WithResidual
from .controllers._residual import load_policy as load_policy
from .controllers._residual import save_policy as save_policy
from .core._cache import enable_compilation_cache as enable_compilation_cache
from .core._references import AbstractReference as AbstractReference
from .core._references import MinJerkReference as MinJerkReference
from .core._references import SampledReference as SampledReference
from .core._references import SinusoidReference as SinusoidReference
from .core._style import look as look
from .core._style import use_style as use_style
from .experiments._claims import CLAIMS as CLAIMS
from .experiments._claims import Claim as Claim
from .experiments._claims import decide_claim as decide_claim
from .experiments._experiment import Experiment as Experiment
from .experiments._experiment import Params as Params
from .experiments._learn import evaluate_policy as evaluate_policy
from .experiments._learn import evolve_policy as evolve_policy
from .experiments._learn import train_policy as train_policy
from .experiments._report import claim_rows as claim_rows
from .experiments._report import report as report
from .experiments._schema import ConfigError as ConfigError
from .experiments._sweep import Sampler as Sampler
from .experiments._sweep import SweepError as SweepError
from .experiments._sweep import SweepSpec as SweepSpec
from .experiments._sweep import open_sweep as open_sweep
from .experiments._sweep import run_sweep as run_sweep
from .experiments._tune import TuneError as TuneError
from .experiments._tune import TuneSpec as TuneSpec
from .experiments._tune import black_box as black_box
from .experiments._tune import evaluate as evaluate
from .experiments._tune import grid_search as grid_search
from .experiments._tune import paired_ratio as paired_ratio
from .experiments._tune import run_tune as run_tune
from .experiments._tune import tune as tune
from .plants import robots as robots
from .plants._dynamics import AbstractModel as AbstractModel
from .plants._dynamics import AbstractRigidBody as AbstractRigidBody
from .plants._dynamics import RRArm as RRArm
from .plants._dynamics import nominal_model as nominal_model
from .plants._dynamics import random_perturbation as random_perturbation
from .plants._gp import GPData as GPData
from .plants._gp import GPFit as GPFit
from .plants._gp import GPModel as GPModel
from .plants._gp import fit_gp as fit_gp
from .plants._gp import identification_data as identification_data
from .plants._gp import model_quality as model_quality
from .plants._payload import TimedPayload as TimedPayload
from .plants._serial import SerialArm as SerialArm
from .sim._animate import animate as animate
from .sim._io import solution_dataset as solution_dataset
from .sim._io import solution_from_dataset as solution_from_dataset
from .sim._loop import Loop as Loop
from .sim._simulate import RK4 as RK4
from .sim._simulate import Integrator as Integrator
from .sim._simulate import Metrics as Metrics
from .sim._simulate import Observation as Observation
from .sim._simulate import Solution as Solution
from .sim._simulate import Status as Status
from .sim._simulate import closed_loop as closed_loop
from .sim._simulate import simulate as simulate
from .sim._simulate import simulate_batch as simulate_batch

__version__ = "0.1.0"
