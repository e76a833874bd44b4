"""The deployment contract: what an actor's inputs and outputs mean, wherever it runs.

An actor is trained in the env, evaluated in the env and in the full pipeline, and flown by the bridge's
runtime from its bundle. All of them must feed it the same observation and read its action the same way:
the camera and depth encoding, the stack, the velocity and target encodings and their bounds, the action's
frame and scaling and the policy rate. `DeploymentSpec` is that contract (the bundle's manifest records it,
`policy.bundle.ActorBundle.deployment` reads it back); `deployment_spec` makes it from an env's settings,
`observation_spec` turns it into the observation's shapes and bounds, and `camera_config` into the camera
the renderer draws. The env, `evaluate` and the bridge's runtime build theirs with these functions, so
none of them restates a field.

Light on purpose: the bundle loader reads the contract and must load with numpy and onnxruntime alone, so
the renderer's camera and the observation's spec (numba, through the renderer) are imported by the two
functions that build them, not by this module.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from sim.errors import UserInputError

if TYPE_CHECKING:
    from policy.config import RewardConfig
    from policy.observation import ObservationSpec
    from sim.world.render import CameraConfig

VELOCITY_BOUND_PER_SPEED_LIMIT = 3.0
"""The velocity observation's bound, per component, is this many times the speed limit (the observation is
clipped to it; a flight never reaches it). Bundles do not record it: every side applies this rule."""


class ContractError(UserInputError):
    """A contract that cannot be met (a camera description without its fields, say)."""


@dataclass(frozen=True)
class CameraSpec:
    """The depth camera a bundle was trained with (the fields of `sim.world.render.CameraConfig`)."""

    width_px: int
    height_px: int
    hfov_deg: float
    max_range_m: float
    depth_kind: str
    mount_offset_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_any(cls, camera: Any) -> CameraSpec:
        """From a mapping or from any object with these attributes (such as a `CameraConfig`)."""
        names = [f.name for f in fields(cls)]
        if isinstance(camera, Mapping):
            missing = [n for n in names[:5] if n not in camera]
            get = camera.get
        else:
            missing = [n for n in names[:5] if not hasattr(camera, n)]

            def get(name: str, default: Any = None) -> Any:
                return getattr(camera, name, default)
        if missing:
            raise ContractError(f"camera {camera!r} lacks {', '.join(missing)}; give all of {', '.join(names[:5])}")
        return cls(width_px=int(get("width_px")), height_px=int(get("height_px")),
                   hfov_deg=float(get("hfov_deg")), max_range_m=float(get("max_range_m")),
                   depth_kind=str(get("depth_kind")),
                   mount_offset_frd_m=tuple(float(v) for v in get("mount_offset_frd_m", (0.0, 0.0, 0.0))),
                   mount_rpy_deg=tuple(float(v) for v in get("mount_rpy_deg", (0.0, 0.0, 0.0))))


@dataclass(frozen=True)
class DeploymentSpec:
    """What a bundle's manifest says about the world around the network (the `manifest_fields` of export)."""

    camera: CameraSpec
    """The camera the actor was trained with."""
    depth_mode: str
    """'shallow' (depth truncated at shallow_truncate_m) or 'deep'."""
    shallow_truncate_m: float
    """Truncation distance of shallow depth, metres (recorded for deep depth too, unused there)."""
    depth_full_scale_m: float
    """The depth that uint8 code 255 means (`RewardConfig.depth_full_scale_m`)."""
    target_encoding: str
    """'unit_vector' (route frame, 2) or 'distance' (metres, 1)."""
    speed_limit_mps: float
    """Action scaling: velocity setpoint = action * speed_limit_mps, per axis."""
    policy_rate_hz: float
    """How often the actor is asked for an action."""
    action_frame: str = "route"
    """Frame of the action and of the velocity and target inputs: the route frame (x along the route)."""
    stack_stride: int = 1
    """Policy steps between the stacked depth frames (policy.observation.DepthStack)."""


def camera_config(camera: CameraSpec) -> CameraConfig:
    """The renderer's camera for a contract's camera description."""
    from sim.world.render import CameraConfig

    return CameraConfig(width_px=camera.width_px, height_px=camera.height_px, hfov_deg=camera.hfov_deg,
                        mount_offset_frd_m=tuple(camera.mount_offset_frd_m),  # type: ignore[arg-type]
                        mount_rpy_deg=tuple(camera.mount_rpy_deg),  # type: ignore[arg-type]
                        max_range_m=camera.max_range_m, depth_kind=camera.depth_kind)  # type: ignore[arg-type]


def deployment_spec(rewards: RewardConfig, camera: Any, speed_limit_mps: float,
                    policy_rate_hz: float, stack_stride: int = 1) -> DeploymentSpec:
    """The contract of an env's settings: the reward variant's depth mode, truncation and target encoding,
    the camera, the action's speed limit, the policy rate and the stack stride."""
    cam = CameraSpec.from_any(camera)
    return DeploymentSpec(camera=cam, depth_mode=rewards.depth_mode, shallow_truncate_m=rewards.shallow_truncate_m,
                          depth_full_scale_m=rewards.depth_full_scale_m(cam.max_range_m),
                          target_encoding=rewards.target_encoding, speed_limit_mps=speed_limit_mps,
                          policy_rate_hz=policy_rate_hz, stack_stride=stack_stride)


def observation_spec(deployment: DeploymentSpec, stack_size: int, distance_bound_m: float,
                     velocity_bound_mps: float | None = None) -> ObservationSpec:
    """The observation's shapes, encodings and bounds under a contract.

    `distance_bound_m` bounds the 'distance' target encoding (the largest container diagonal the actor
    meets); `velocity_bound_mps` None: `VELOCITY_BOUND_PER_SPEED_LIMIT` times the speed limit.
    """
    from policy.observation import ObservationSpec

    velocity_bound = velocity_bound_mps if velocity_bound_mps is not None \
        else VELOCITY_BOUND_PER_SPEED_LIMIT * deployment.speed_limit_mps
    return ObservationSpec(
        stack_size=stack_size, height_px=deployment.camera.height_px, width_px=deployment.camera.width_px,
        depth_mode=deployment.depth_mode,  # type: ignore[arg-type]
        depth_full_scale_m=deployment.depth_full_scale_m,
        target_encoding=deployment.target_encoding,  # type: ignore[arg-type]
        velocity_bound_mps=float(velocity_bound), distance_bound_m=float(distance_bound_m),
        stack_stride=deployment.stack_stride)
