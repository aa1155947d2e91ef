"""arfbl-jax: differentiable, batched simulation of FBL / RFBL / ARFBL trajectory
tracking for robot manipulators (Abdelwahab et al., "Adaptive Robust Controller for
handling Unknown Uncertainty of Robotic Manipulators")."""

import jax

# Control experiments need float64 (tolerances of 1e-8 in the tests, stiff switching).
jax.config.update("jax_enable_x64", True)

from ._bounds import robust_bounds as robust_bounds
from ._controllers import (
    ARFBL as ARFBL,
    FBL as FBL,
    RFBL as RFBL,
    AbstractController as AbstractController,
    Gains as Gains,
    RobustBounds as RobustBounds,
    Switching as Switching,
)
from ._dynamics import (
    AbstractModel as AbstractModel,
    RRArm as RRArm,
    nominal_model as nominal_model,
    random_perturbation as random_perturbation,
)
from ._gp import (
    GPData as GPData,
    GPFit as GPFit,
    GPModel as GPModel,
    fit_gp as fit_gp,
    identification_data as identification_data,
    model_quality as model_quality,
)
from ._references import SinusoidReference as SinusoidReference
from ._simulate import (
    RK4 as RK4,
    Integrator as Integrator,
    Metrics as Metrics,
    Observation as Observation,
    Solution as Solution,
    closed_loop as closed_loop,
    simulate as simulate,
)

__version__ = "0.1.0"
