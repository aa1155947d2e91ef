"""arfbl-jax: differentiable, batched simulation of FBL / RFBL / ARFBL (and baselines) trajectory
tracking for robot manipulators (Abdelwahab et al., "Adaptive Robust Controller for
handling Unknown Uncertainty of Robotic Manipulators")."""

import jax

# Control experiments need float64 (tolerances of 1e-8 in the tests, stiff switching).
jax.config.update("jax_enable_x64", True)

from . import robots as robots
from ._adaptive import SlotineLi as SlotineLi
from ._adaptive import christoffel_torque as christoffel_torque
from ._adaptive import coriolis_matrix as coriolis_matrix
from ._adaptive import regressor as regressor
from ._bounds import BoundsGrid as BoundsGrid
from ._bounds import RobustBounds as RobustBounds
from ._bounds import robust_bounds as robust_bounds
from ._claims import CLAIMS as CLAIMS
from ._claims import Claim as Claim
from ._claims import decide_claim as decide_claim
from ._controllers import ARFBL as ARFBL
from ._controllers import FBL as FBL
from ._controllers import GPRFBL as GPRFBL
from ._controllers import RFBL as RFBL
from ._controllers import AbstractController as AbstractController
from ._controllers import AbstractRobustFBL as AbstractRobustFBL
from ._controllers import Gains as Gains
from ._controllers import Response as Response
from ._controllers import Signals as Signals
from ._controllers import SlidingMode as SlidingMode
from ._controllers import Slopes as Slopes
from ._controllers import Surfaces as Surfaces
from ._controllers import Switching as Switching
from ._controllers import rfbl_rho_limit as rfbl_rho_limit
from ._dynamics import AbstractModel as AbstractModel
from ._dynamics import AbstractRigidBody as AbstractRigidBody
from ._dynamics import RRArm as RRArm
from ._dynamics import nominal_model as nominal_model
from ._dynamics import random_perturbation as random_perturbation
from ._experiment import Experiment as Experiment
from ._experiment import Params as Params
from ._gp import GPData as GPData
from ._gp import GPFit as GPFit
from ._gp import GPModel as GPModel
from ._gp import fit_gp as fit_gp
from ._gp import identification_data as identification_data
from ._gp import model_quality as model_quality
from ._loop import Loop as Loop
from ._payload import TimedPayload as TimedPayload
from ._references import AbstractReference as AbstractReference
from ._references import MinJerkReference as MinJerkReference
from ._references import SampledReference as SampledReference
from ._references import SinusoidReference as SinusoidReference
from ._registry import ControllerEntry as ControllerEntry
from ._registry import Option as Option
from ._registry import Param as Param
from ._registry import register_controller as register_controller
from ._registry import registered_controllers as registered_controllers
from ._registry import unregister_controller as unregister_controller
from ._report import claim_rows as claim_rows
from ._report import report as report
from ._schema import ConfigError as ConfigError
from ._serial import SerialArm as SerialArm
from ._simulate import RK4 as RK4
from ._simulate import Integrator as Integrator
from ._simulate import Metrics as Metrics
from ._simulate import Observation as Observation
from ._simulate import Solution as Solution
from ._simulate import Status as Status
from ._simulate import closed_loop as closed_loop
from ._simulate import simulate as simulate
from ._sweep import Sampler as Sampler
from ._sweep import SweepError as SweepError
from ._sweep import SweepSpec as SweepSpec
from ._sweep import open_sweep as open_sweep
from ._sweep import run_sweep as run_sweep
from ._tune import TuneError as TuneError
from ._tune import TuneSpec as TuneSpec
from ._tune import black_box as black_box
from ._tune import evaluate as evaluate
from ._tune import grid_search as grid_search
from ._tune import paired_ratio as paired_ratio
from ._tune import run_tune as run_tune
from ._tune import tune as tune

__version__ = "0.1.0"
