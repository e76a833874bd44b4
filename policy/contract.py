"""The deployment contract: what an actor's inputs and outputs mean, wherever it runs.

An actor is trained in the env, evaluated in the env and in the full pipeline, and flown by the bridge's
runtime from its bundle. All of them must feed it the same observation and read its action the same way:
the camera and depth encoding, the stack, the velocity and target encodings and their bounds, the action's
frame, scaling and pipeline (`policy.action.ActionConfig`, whole) and the policy rate. `DeploymentSpec` is
that contract (the bundle's manifest records it whole as `contract`, `DeploymentSpec.from_mapping` and
`policy.bundle.ActorBundle.deployment` read it back); `deployment_spec` makes it from an env's settings,
`observation_spec` turns it into the observation's shapes and bounds, and `camera_config` into the camera
the renderer draws. The env, `evaluate` and the bridge's runtime build theirs with these functions, so
none of them restates a field.

Light on purpose: the bundle loader reads the contract and must load with numpy and onnxruntime alone, so
the renderer's camera and the observation's spec (numba, through the renderer) are imported by the two
functions that build them, not by this module.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

from policy.action import ActionConfig
from sim.errors import UserInputError
from sim.validation import is_finite_number, require_fields_positive, require_whole_number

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

    def __post_init__(self) -> None:
        try:
            require_whole_number("CameraSpec", "width_px", self.width_px, minimum=1)
            require_whole_number("CameraSpec", "height_px", self.height_px, minimum=1)
            require_fields_positive(self, ("hfov_deg", "max_range_m"))
        except ValueError as exc:
            raise ContractError(str(exc)) from None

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
    """Everything an actor's inputs and outputs mean: what a bundle's manifest records whole (`contract`)."""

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
    policy_rate_hz: float
    """How often the actor is asked for an action."""
    action: ActionConfig = field(default_factory=ActionConfig)
    """The action's scaling, pipeline and altitude hold (policy.action): the setpoint is built from it alone."""
    action_frame: str = "route"
    """Frame of the action and of the velocity and target inputs: the route frame (x along the route)."""
    stack_size: int = 4
    """k, the depth frames per observation."""
    stack_stride: int = 1
    """Policy steps between the stacked depth frames (policy.observation.DepthStack)."""
    velocity_bound_mps: float | None = None
    """The velocity input's clip, m/s per component; None: VELOCITY_BOUND_PER_SPEED_LIMIT x the speed limit."""
    distance_bound_m: float | None = None
    """The 'distance' target's clip, metres (the largest container diagonal trained on); None: the diagonal
    of the container flown (bundles that did not record it)."""

    def __post_init__(self) -> None:
        if self.depth_mode not in ("shallow", "deep"):
            raise ContractError(f"contract depth_mode = {self.depth_mode!r}: expected 'shallow' or 'deep'")
        if self.target_encoding not in TARGET_DIMS:
            raise ContractError(f"contract target_encoding = {self.target_encoding!r}: expected one of "
                                f"{', '.join(TARGET_DIMS)}")
        if self.action_frame != "route":
            raise ContractError(f"contract action_frame = {self.action_frame!r}: this snakefly flies 'route' only")
        try:
            require_fields_positive(self, ("shallow_truncate_m", "depth_full_scale_m", "policy_rate_hz"))
            require_fields_positive(self, ("velocity_bound_mps", "distance_bound_m"), allow_none=True)
            require_whole_number("DeploymentSpec", "stack_size", self.stack_size, minimum=1)
            require_whole_number("DeploymentSpec", "stack_stride", self.stack_stride, minimum=1)
        except ValueError as exc:
            raise ContractError(str(exc)) from None

    @property
    def speed_limit_mps(self) -> float:
        """Action scaling: the wanted velocity is action x this, per axis (policy.action)."""
        return self.action.speed_limit_mps

    @property
    def target_dim(self) -> int:
        """Length of the target input: 2 (unit vector) or 1 (distance)."""
        return TARGET_DIMS[self.target_encoding]

    @property
    def velocity_dim(self) -> int:
        """Length of the velocity input: the estimate's route-frame (vx, vy), then the previous setpoint's when
        the action pipeline keeps one."""
        return 2 * VELOCITY_PAIR if self.action.stateful else VELOCITY_PAIR

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists): what a manifest's `contract` holds; `from_mapping` reads it back."""
        data = asdict(self)
        data["camera"]["mount_offset_frd_m"] = list(self.camera.mount_offset_frd_m)
        data["camera"]["mount_rpy_deg"] = list(self.camera.mount_rpy_deg)
        return data

    @classmethod
    def from_mapping(cls, data: Any, where: str = "contract") -> DeploymentSpec:
        """The contract of a mapping such as `as_dict` writes; ContractError names the field (`where.field`)."""
        if not isinstance(data, Mapping):
            raise ContractError(f"{where} must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise ContractError(f"{where} has unknown field(s) {', '.join(unknown)[:200]}: written by a newer "
                                f"snakefly? upgrade snakefly")
        camera = _mapping(data, "camera", where)
        action = _mapping(data, "action", where)
        cam = {name: _typed(camera, name, types, f"{where}.camera") for name, types in _CAMERA_FIELDS}
        for name in ("mount_offset_frd_m", "mount_rpy_deg"):
            cam[name] = _triple(cam[name], f"{where}.camera.{name}")
        unknown_action = sorted(str(k) for k in action if k not in _ACTION_FIELDS)
        if unknown_action:
            raise ContractError(f"{where}.action has unknown field(s) {', '.join(unknown_action)[:200]}")
        action_values = {name: _typed(action, name, types, f"{where}.action")
                         for name, types in _ACTION_FIELDS.items() if name in action}
        values: dict[str, Any] = {name: _typed(data, name, types, where) for name, types in _TOP_FIELDS
                                  if name in data or name in _REQUIRED_TOP}
        try:
            return cls(camera=CameraSpec(**cam), action=ActionConfig(**action_values), **values)
        except (ValueError, ContractError) as exc:  # the classes' own checks: named as the manifest's fields
            message = str(exc)
            for owner, path in (("CameraSpec.", f"{where}.camera."), ("ActionConfig.", f"{where}.action."),
                                ("DeploymentSpec.", f"{where}."), ("contract ", f"{where}.")):
                message = message.replace(owner, path)
            raise ContractError(message) from None


TARGET_DIMS = {"unit_vector": 2, "distance": 1}
"""Length of the target input per target encoding."""
VELOCITY_PAIR = 2
"""A route-frame horizontal velocity: (x along the route, y to its left)."""

_NUMBER = (int, float)
_CAMERA_FIELDS = (("width_px", (int,)), ("height_px", (int,)), ("hfov_deg", _NUMBER), ("max_range_m", _NUMBER),
                  ("depth_kind", (str,)), ("mount_offset_frd_m", (list,)), ("mount_rpy_deg", (list,)))
_ACTION_FIELDS = {"speed_limit_mps": _NUMBER, "altitude_gain_per_s": _NUMBER, "climb_rate_limit_mps": _NUMBER,
                  "pipeline": (str,), "max_setpoint_change_mps": _NUMBER, "setpoint_time_constant_s": _NUMBER}
_TOP_FIELDS = (("depth_mode", (str,)), ("shallow_truncate_m", _NUMBER), ("depth_full_scale_m", _NUMBER),
               ("target_encoding", (str,)), ("policy_rate_hz", _NUMBER), ("action_frame", (str,)),
               ("stack_size", (int,)), ("stack_stride", (int,)), ("velocity_bound_mps", (*_NUMBER, type(None))),
               ("distance_bound_m", (*_NUMBER, type(None))))
_REQUIRED_TOP = {"depth_mode", "shallow_truncate_m", "depth_full_scale_m", "target_encoding", "policy_rate_hz",
                 "stack_size", "stack_stride"}


def _mapping(data: Mapping[str, Any], name: str, where: str) -> Mapping[str, Any]:
    value = data.get(name)
    if not isinstance(value, Mapping):
        raise ContractError(f"{where}.{name} must be a JSON object, got {str(value)[:80]!r}")
    return value


def _typed(data: Mapping[str, Any], name: str, types: tuple[type, ...], where: str) -> Any:
    if name not in data:
        raise ContractError(f"{where}.{name} is missing; re-export the actor with `snakefly export`")
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, types):
        names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
        raise ContractError(f"{where}.{name} = {str(value)[:80]!r} must be of type {names}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ContractError(f"{where}.{name} = {value!r} must be finite")
    return value


def _triple(value: list[Any], where: str) -> tuple[float, float, float]:
    if len(value) != 3 or not all(is_finite_number(v) for v in value):
        raise ContractError(f"{where} = {str(value)[:80]} must be three finite numbers")
    return (float(value[0]), float(value[1]), float(value[2]))


def camera_config(camera: CameraSpec) -> CameraConfig:
    """The renderer's camera for a contract's camera description."""
    from sim.world.render import CameraConfig

    return CameraConfig(width_px=camera.width_px, height_px=camera.height_px, hfov_deg=camera.hfov_deg,
                        mount_offset_frd_m=tuple(camera.mount_offset_frd_m),  # type: ignore[arg-type]
                        mount_rpy_deg=tuple(camera.mount_rpy_deg),  # type: ignore[arg-type]
                        max_range_m=camera.max_range_m, depth_kind=camera.depth_kind)  # type: ignore[arg-type]


def deployment_spec(rewards: RewardConfig, camera: Any, action: ActionConfig | float, policy_rate_hz: float,
                    stack_stride: int = 1, *, stack_size: int = 4, velocity_bound_mps: float | None = None,
                    distance_bound_m: float | None = None) -> DeploymentSpec:
    """The contract of an env's settings: the reward variant's depth mode, truncation and target encoding,
    the camera, the action config (or just its speed limit), the policy rate, the stack and the bounds."""
    cam = CameraSpec.from_any(camera)
    action = action if isinstance(action, ActionConfig) else ActionConfig(speed_limit_mps=float(action))
    return DeploymentSpec(camera=cam, depth_mode=rewards.depth_mode, shallow_truncate_m=rewards.shallow_truncate_m,
                          depth_full_scale_m=rewards.depth_full_scale_m(cam.max_range_m),
                          target_encoding=rewards.target_encoding, policy_rate_hz=policy_rate_hz, action=action,
                          stack_size=stack_size, stack_stride=stack_stride, velocity_bound_mps=velocity_bound_mps,
                          distance_bound_m=distance_bound_m)


def observation_spec(deployment: DeploymentSpec, container_diagonal_m: float) -> ObservationSpec:
    """The observation's shapes, encodings and bounds under a contract.

    `container_diagonal_m` (the container flown) bounds the 'distance' target only where the contract
    records no bound of its own; the velocity bound is the contract's, or its rule.
    """
    from policy.observation import ObservationSpec

    velocity_bound = deployment.velocity_bound_mps if deployment.velocity_bound_mps is not None \
        else VELOCITY_BOUND_PER_SPEED_LIMIT * deployment.speed_limit_mps
    distance_bound = deployment.distance_bound_m if deployment.distance_bound_m is not None \
        else container_diagonal_m
    return ObservationSpec(
        stack_size=deployment.stack_size, height_px=deployment.camera.height_px, width_px=deployment.camera.width_px,
        depth_mode=deployment.depth_mode,  # type: ignore[arg-type]
        depth_full_scale_m=deployment.depth_full_scale_m,
        target_encoding=deployment.target_encoding,  # type: ignore[arg-type]
        velocity_bound_mps=float(velocity_bound), distance_bound_m=float(distance_bound),
        stack_stride=deployment.stack_stride, previous_setpoint=deployment.action.stateful)
