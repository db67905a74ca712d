"""torchbtf: Bidirectional Texture Functions modelled by Markovian random fields (BTF-SAR).

Layers: pyramids (:mod:`torchbtf.pyramid`), supports (:mod:`torchbtf.support`), factor models
(:mod:`torchbtf.models`: SAR, CAR, GMRF), BTF data (:mod:`torchbtf.data`), range maps
(:mod:`torchbtf.rangemap`), the roller, segmentation, the whole BTF-SAR model, rendering.
"""
from .models import (FactorModel, FactorParams, SAREstimator, SARParams, SARSynthesizer, UnstableModelError,
                     available_models, factor_model, params_from_state, sar_standard_errors)
from .pyramid import GaussianPyramid, LaplacianPyramid, collapse, gaussian_pyramid, laplacian_pyramid
from .support import Support

__version__ = "0.1.0"
