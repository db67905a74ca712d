"""Factor models: SAR, CAR and GMRF behind one interface (see :mod:`torchbtf.models.base`)."""
from .base import (FactorModel, FactorParams, UnstableModelError, available_models, factor_model,
                   params_from_state, register)
from .sar import SAREstimator, SARParams, SARSynthesizer, sar_standard_errors
from . import car, gmrf  # noqa: E402,F401  (register the other factor models)

__all__ = ["FactorModel", "FactorParams", "UnstableModelError", "available_models", "factor_model",
           "params_from_state", "register", "SAREstimator", "SARParams", "SARSynthesizer",
           "sar_standard_errors"]
