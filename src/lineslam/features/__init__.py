"""Landmark kinds. Each module gives h, its inverse g and their Jacobians, vectorized.

Every feature kind is 2-dimensional (a line (ρ, φ) or a point (x, y)), which keeps the joint
state's index bookkeeping uniform: feature i occupies rows 3 + 2i and 4 + 2i.
"""

from lineslam.features.base import FEATURE_DIM, FeatureKind, FeatureModel, model_for

__all__ = ["FEATURE_DIM", "FeatureKind", "FeatureModel", "model_for"]
