"""Landmark kinds. Each module gives h, its inverse g and their Jacobians, vectorized.

Every feature kind is 2-dimensional (a line (ρ, φ) or a point (x, y)), which keeps the joint
state's index bookkeeping uniform: feature i occupies rows 3 + 2i and 4 + 2i. This package is
the registry of the kinds' models (``model_for``).
"""

from lineslam.features.base import FEATURE_DIM, FeatureKind, FeatureModel
from lineslam.features.lines import LINE_MODEL
from lineslam.features.points import POINT_MODEL

__all__ = ["FEATURE_DIM", "FeatureKind", "FeatureModel", "model_for"]


def model_for(kind: FeatureKind) -> FeatureModel:
    """The model of a feature kind."""
    return LINE_MODEL if kind == FeatureKind.LINE else POINT_MODEL
