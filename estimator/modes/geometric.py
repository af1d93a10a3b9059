"""The ``geometric`` mode: the paper's per-frame ray-sphere fusion
(:func:`estimator.fusion.geometric.geometric_fusion`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from estimator.fusion.geometric import ARC_TOLERANCE, CASES, EPSILON, geometric_fusion
from estimator.fusion.inputs import FusionInputs, rhythm_spec, with_shoulder_rhythm
from estimator.modes import FusionMode, field_parameters, register_mode
from estimator.modes.filters import ARM_PARAMETERS
from estimator.modes.results import FusionResult


@register_mode
@dataclass(frozen=True)
class GeometricMode(FusionMode):
    """The paper's per-frame ray-sphere fusion. ``epsilon`` (m): eq. 7's tolerance for rays that miss
    the sphere; ``arc_tolerance`` (m): how far a candidate may lie from the flexion arc;
    ``shoulder_rhythm``: the shoulder joint moving with the humerus, as the filters' default has it
    (off: the paper's fixed shoulder)."""

    name: ClassVar[str] = "geometric"
    probabilistic: ClassVar[bool] = False
    epsilon: float = EPSILON
    arc_tolerance: float = ARC_TOLERANCE
    shoulder_rhythm: bool | tuple = False

    def run(self, inputs: FusionInputs) -> FusionResult:
        if rhythm_spec(self.shoulder_rhythm) is not None:
            inputs = with_shoulder_rhythm(inputs, rhythm_spec(self.shoulder_rhythm))
        g = geometric_fusion(inputs, self.epsilon, self.arc_tolerance)
        elbow, wrist, R, flexion = g.elbow, g.wrist, g.R, g.flexion
        codes = np.asarray(g.case)
        diagnostics = {f"frames_{name}": int((codes == k).sum()) for k, name in enumerate(CASES)}
        return FusionResult(inputs.cam_t, elbow, wrist, R, flexion, diagnostics=diagnostics)


GeometricMode.PARAMETERS = {
    **field_parameters(GeometricMode),
    "shoulder_rhythm": ARM_PARAMETERS["shoulder_rhythm"],
}
