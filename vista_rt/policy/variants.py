"""The policy variants of the paper (method, baselines, ablations) as data.

One model code path (:class:`vista_rt.policy.model.PolicyModel`) switches its branches on and
off from a :class:`VariantSpec`:

==============  ============  ===========  ============  ========  ===============
variant         global cloud  wrist cloud  deformation   tactile   gripper action
==============  ============  ===========  ============  ========  ===============
vista           yes           no           gated         no        relative
vista-abs       yes           no           gated         no        absolute
vista-cat       yes           no           concat        no        relative
vista-mlp       yes           no           mlp (gated)   no        relative
dp3             yes           no           none          no        relative
dp3-wrist       yes           yes          none          no        relative
dp3-wrist-abs   yes           yes          none          no        absolute
tdf-dm          yes           no           none          yes       relative
==============  ============  ===========  ============  ========  ===============

``deformation``: ``gated`` is the paper's spatio-temporal encoder with the energy gate,
``concat`` the same encoder without the gate (VISTA-Cat), ``mlp`` an MLP over the flattened VDF
window, gated (VISTA-MLP). Relative variants predict the gripper increment (dataset action
column 7), absolute ones the gripper width (column 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from vista_rt.record import ACTION_ABS_GRIPPER, ACTION_REL_GRIPPER

Deformation = Literal["none", "gated", "concat", "mlp"]
GripperAction = Literal["relative", "absolute"]


@dataclass(frozen=True)
class VariantSpec:
    name: str
    wrist_cloud: bool  # wrist point cloud (gripper-root frame) as a second PointNet input
    deformation: Deformation  # VDF branch
    tactile: bool  # tactile pad image (camera role "tactile") through a small CNN
    gripper_action: GripperAction

    @property
    def gated(self) -> bool:
        """Whether the deformation feature passes through the energy gate."""
        return self.deformation in ("gated", "mlp")

    @property
    def gripper_column(self) -> int:
        """The dataset action column the gripper dimension is trained on."""
        return ACTION_REL_GRIPPER if self.gripper_action == "relative" else ACTION_ABS_GRIPPER

    def obs_keys(self) -> tuple[str, ...]:
        """The observation tensors this variant reads (the dataset's ``data/*`` keys)."""
        keys = ["point_cloud", "state"]
        if self.wrist_cloud:
            keys.append("wrist_point_cloud")
        if self.deformation != "none":
            keys += ["vdf", "c_t"]
        if self.tactile:
            keys.append("tactile")
        return tuple(keys)


VARIANTS: dict[str, VariantSpec] = {
    s.name: s
    for s in (
        VariantSpec("vista", wrist_cloud=False, deformation="gated", tactile=False, gripper_action="relative"),
        VariantSpec("dp3", wrist_cloud=False, deformation="none", tactile=False, gripper_action="relative"),
        VariantSpec("dp3-wrist", wrist_cloud=True, deformation="none", tactile=False, gripper_action="relative"),
        VariantSpec("vista-abs", wrist_cloud=False, deformation="gated", tactile=False, gripper_action="absolute"),
        VariantSpec("dp3-wrist-abs", wrist_cloud=True, deformation="none", tactile=False, gripper_action="absolute"),
        VariantSpec("vista-cat", wrist_cloud=False, deformation="concat", tactile=False, gripper_action="relative"),
        VariantSpec("vista-mlp", wrist_cloud=False, deformation="mlp", tactile=False, gripper_action="relative"),
        VariantSpec("tdf-dm", wrist_cloud=False, deformation="none", tactile=True, gripper_action="relative"),
    )
}


def get_variant(name: str) -> VariantSpec:
    spec = VARIANTS.get(name)
    if spec is None:
        raise ValueError(f"unknown policy variant {name!r}; known variants: {', '.join(VARIANTS)}")
    return spec
