"""The mission model: a scene (container and obstacles), the route through it and how trials are drawn.

Pydantic classes, validated field by field; every coordinate is in the mission frame (metres, z up; see
`sim.world.frames` and docs/conventions.md). The file format is documented in docs/missions.md. Loading a file,
the error messages that name file, line and field, and the checks that need the scene's geometry (start and
goal outside obstacles and inside the geofence) are `sim.world.mission`'s; the geometry (`sim.world.geometry`) is built
from these classes.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sim.world.frames import PX4_SITL_HOME, GeodeticPoint

# Scenes are rooms, not planets: bounding every length and coordinate keeps the geometry kernels in the
# range where float64 arithmetic is exact enough (1e308 or 5e-324 m would overflow or divide by zero).
MAX_EXTENT_M = 100_000.0
MIN_SIZE_M = 0.001
PositiveLength = Annotated[float, Field(ge=MIN_SIZE_M, le=MAX_EXTENT_M, allow_inf_nan=False)]
NonNegativeLength = Annotated[float, Field(ge=0.0, le=MAX_EXTENT_M, allow_inf_nan=False)]
Finite = Annotated[float, Field(ge=-MAX_EXTENT_M, le=MAX_EXTENT_M, allow_inf_nan=False)]
Point2 = tuple[Finite, Finite]
Point3 = tuple[Finite, Finite, Finite]

# The goal must be reachable by a vehicle whose position is only known to GPS accuracy.
MIN_GOAL_RADIUS_M = 0.2


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Container(_Strict):
    """The closed box the vehicle flies in; its walls, floor and ceiling are obstacles."""

    length_m: PositiveLength
    width_m: PositiveLength
    height_m: PositiveLength


class Route(_Strict):
    """The predefined route: the straight segment from `start` to `goal` (mission frame, metres)."""

    start: Point3
    goal: Point3
    goal_radius_m: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] = 1.0

    @field_validator("goal_radius_m")
    @classmethod
    def _goal_radius_not_tiny(cls, v: float) -> float:
        if v < MIN_GOAL_RADIUS_M:
            raise ValueError(f"must be at least {MIN_GOAL_RADIUS_M} m so that arrival can be detected")
        return v

    @model_validator(mode="after")
    def _start_is_not_goal(self) -> Route:
        if math.dist(self.start, self.goal) <= self.goal_radius_m:
            raise ValueError("start lies within goal_radius_m of goal; move the goal further away")
        return self

    @property
    def length_m(self) -> float:
        """Length of the route segment."""
        return math.dist(self.start, self.goal)


class HexPrism(_Strict):
    """A regular hexagonal prism standing on the floor. `diameter_m` is across the corners."""

    shape: Literal["hex_prism"]
    center: Point2
    diameter_m: PositiveLength
    height_m: PositiveLength
    yaw_deg: Annotated[float, Field(ge=-3600.0, le=3600.0, allow_inf_nan=False)] = 0.0


class Box(_Strict):
    """A box centred at `center` (x, y, z) with edge lengths `size_m` (along its own x, y, z), yawed."""

    shape: Literal["box"]
    center: Point3
    size_m: tuple[PositiveLength, PositiveLength, PositiveLength]
    yaw_deg: Annotated[float, Field(ge=-3600.0, le=3600.0, allow_inf_nan=False)] = 0.0


class Cylinder(_Strict):
    """A vertical cylinder standing on the floor at `center` (x, y)."""

    shape: Literal["cylinder"]
    center: Point2
    radius_m: PositiveLength
    height_m: PositiveLength


class Sphere(_Strict):
    """A sphere centred at `center` (x, y, z)."""

    shape: Literal["sphere"]
    center: Point3
    radius_m: PositiveLength


class DoorOpening(_Strict):
    """The rectangular hole in a door panel.

    `bottom_m` is the height of its sill above the floor, `offset_m` shifts its centre along the panel
    (positive towards the panel's +y side when yaw_deg is 0).
    """

    width_m: PositiveLength
    height_m: PositiveLength
    bottom_m: NonNegativeLength = 0.0
    offset_m: Finite = 0.0


class Door(_Strict):
    """A wall panel standing on the floor at `center` (x, y) with a rectangular opening.

    At yaw 0 the panel spans y (its `width_m`) and is `thickness_m` thick along x.
    """

    shape: Literal["door"]
    center: Point2
    width_m: PositiveLength
    height_m: PositiveLength
    thickness_m: PositiveLength
    yaw_deg: Annotated[float, Field(ge=-3600.0, le=3600.0, allow_inf_nan=False)] = 0.0
    opening: DoorOpening

    @model_validator(mode="after")
    def _opening_fits(self) -> Door:
        o = self.opening
        if abs(o.offset_m) + o.width_m / 2 > self.width_m / 2:
            raise ValueError(
                f"opening (width {o.width_m} m, offset {o.offset_m} m) does not fit in the panel of width "
                f"{self.width_m} m; make |offset_m| + width_m/2 at most width_m/2 of the panel"
            )
        if o.bottom_m + o.height_m > self.height_m:
            raise ValueError(
                f"opening top (bottom_m + height_m = {o.bottom_m + o.height_m} m) is above the panel height "
                f"{self.height_m} m; lower the opening or raise the panel"
            )
        return self


Obstacle = Annotated[HexPrism | Box | Cylinder | Sphere | Door, Field(discriminator="shape")]
SHAPES = ("hex_prism", "box", "cylinder", "sphere", "door")


class Trials(_Strict):
    """How evaluation draws trials: count, start jitter (uniform, +-metres per mission axis), time limit."""

    count: Annotated[int, Field(gt=0)] = 100
    start_jitter_m: tuple[NonNegativeLength, NonNegativeLength, NonNegativeLength] = (0.0, 0.0, 0.0)
    time_limit_s: PositiveLength = 90.0


class Home(_Strict):
    """Geodetic position of the mission origin (for GPS and GLOBAL_POSITION_INT)."""

    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = PX4_SITL_HOME.lat_deg
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = PX4_SITL_HOME.lon_deg
    alt_m: Finite = PX4_SITL_HOME.alt_m

    def geodetic(self) -> GeodeticPoint:
        """This home as a `GeodeticPoint`."""
        return GeodeticPoint(self.lat_deg, self.lon_deg, self.alt_m)


class Mission(_Strict):
    """A scene (container and obstacles), the route through it, and how trials are run."""

    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    container: Container
    route: Route
    obstacles: list[Obstacle] = Field(default_factory=list)
    trials: Trials = Field(default_factory=Trials)
    home: Home = Field(default_factory=Home)
