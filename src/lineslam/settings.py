"""The base of every settings model (config sections, front-end and source parameters).

Frozen, no unknown keys, no NaN or infinity, and no finite value so large that it can only be
a typo or a corrupt file: no setting of a 2D robot's filter (m, s, degrees, counts) comes near
1e12, and squaring 1e200 overflows a Python float."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, model_validator

LARGEST_SETTING = 1e12


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    @model_validator(mode="after")
    def _sane_scale(self) -> Settings:
        for name in type(self).model_fields:
            value = getattr(self, name)
            values = value if isinstance(value, tuple | list) else (value,)
            if any(isinstance(v, float) and abs(v) > LARGEST_SETTING for v in values):
                raise ValueError(
                    f"{name} = {value} is out of range (|value| ≤ {LARGEST_SETTING:g})"
                )
        return self
