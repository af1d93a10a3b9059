"""The ``geometric`` mode: the paper's per-frame ray-sphere fusion
(:func:`estimator.fusion.geometric.geometric_fusion`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from estimator.fusion.geometric import ARC_TOLERANCE, CASES, EPSILON, geometric_fusion
from estimator.fusion.inputs import FusionInputs
from estimator.modes import FusionMode, field_parameters, register_mode
from estimator.modes.results import FusionResult


@register_mode
@dataclass(frozen=True)
class GeometricMode(FusionMode):
    """The paper's per-frame ray-sphere fusion. ``epsilon`` (m): eq. 7's tolerance for rays that miss
    the sphere; ``arc_tolerance`` (m): how far a candidate may lie from the flexion arc."""

    name: ClassVar[str] = "geometric"
    probabilistic: ClassVar[bool] = False
    epsilon: float = EPSILON
    arc_tolerance: float = ARC_TOLERANCE

    def run(self, inputs: FusionInputs) -> FusionResult:
        g = geometric_fusion(inputs, self.epsilon, self.arc_tolerance)
        elbow, wrist, R, flexion = g.elbow, g.wrist, g.R, g.flexion
        codes = np.asarray(g.case)
        diagnostics = {f"frames_{name}": int((codes == k).sum()) for k, name in enumerate(CASES)}
        return FusionResult(inputs.cam_t, elbow, wrist, R, flexion, diagnostics=diagnostics)


GeometricMode.PARAMETERS = field_parameters(GeometricMode)
