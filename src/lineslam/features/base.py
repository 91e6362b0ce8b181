"""The contract every landmark model fulfils, so state, association and update stay generic."""

from __future__ import annotations

from enum import IntEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from lineslam.arrays import FloatArray

FEATURE_DIM = 2


class FeatureKind(IntEnum):
    LINE = 0
    POINT = 1


class FeatureModel(Protocol):
    """Measurement model of one landmark kind, vectorized over features and observations."""

    kind: FeatureKind

    def predict(
        self, pose: FloatArray, features: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """h for n features (n, 2): predictions (n, 2), H_r (n, 2, 3), H_f (n, 2, 2).

        Predictions may be in an unnormalized form (e.g. a signed ρ): ``innovations`` aligns
        each observation to it.
        """
        ...

    def innovations(
        self, z: FloatArray, r: FloatArray, predicted: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Innovations of m observations against n predictions: v (m, n, 2) and the observation
        covariances expressed in the prediction's convention, R' (m, n, 2, 2)."""
        ...

    def initialize(
        self, pose: FloatArray, z: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The inverse g: a feature from one observation. Returns f (2,), G_r (2, 3), G_z (2, 2)."""
        ...

    def normalize(self, feature: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The canonical form of a feature and the Jacobian D of that re-parametrization."""
        ...

    def canonical(self, features: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Vectorized ``normalize`` for (n, 2) features, whose D is a diagonal of ±1: the
        canonical values and which components changed sign (n, 2)."""
        ...

    def off_canonical(self, features: FloatArray) -> NDArray[np.bool_]:
        """Which of (n, 2) features ``canonical`` would change (n,): the others are left
        bit-identical by it, so only these need the (costlier) pass."""
        ...

    def canonicalize(self, features: FloatArray) -> NDArray[np.bool_] | None:
        """``canonical`` in place on (n, 2) features (e.g. a view of x), the same bits: which
        components changed sign (n, 2), or None when none did."""
        ...
