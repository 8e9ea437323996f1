"""The simulation set-ups of Sec. 5.1: the single source of truth for the paper's numbers."""

from __future__ import annotations

import math
from dataclasses import dataclass

from mjcbf.errors import UnknownNameError
from mjcbf.validate import positive, real, text, vector

G_EARTH = 9.81  # [m/s^2]


@dataclass(frozen=True)
class Scenario:
    """One simulation set-up (Sec. 5.1; see docs/errata.md, erratum 6, for the unstated parts).

    Attributes:
        name: Registry key.
        q0: Initial joint angles q(0) [rad].
        qd0: Initial joint velocities q̇(0) [rad/s].
        reference: Reference r [rad] (the paper prints "m": erratum 6).
        kp: Proportional gain K_p of Eq. 5 [1/s^2].
        kd: Derivative gain K_d of Eq. 5 [1/s].
        obstacle_center: y_o [m].
        obstacle_radius: δ_o [m].
        duration: Simulated time [s].
        gravity: Gravity along -y [m/s^2] (not stated by the paper: 0 and 9.81 are both shipped).
        m1, m2: Point masses [kg]. l1, l2: Link lengths [m].
    """

    name: str
    q0: tuple[float, float] = (-math.pi / 2 - 0.25, -math.pi / 8)
    qd0: tuple[float, float] = (0.0, 0.0)
    reference: tuple[float, float] = (-math.pi / 2, 0.0)
    kp: float = 0.1
    kd: float = 0.05
    obstacle_center: tuple[float, float] = (0.0, -2.0)
    obstacle_radius: float = 0.2
    duration: float = 60.0
    gravity: float = 0.0
    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0

    def __post_init__(self) -> None:
        text("Scenario name", self.name)
        for field, unit in (("q0", "[rad]"), ("qd0", "[rad/s]"), ("reference", "[rad]")):
            value = vector(f"Scenario {field}", getattr(self, field), (2,), unit)
            object.__setattr__(self, field, tuple(value.tolist()))
        center = vector("Scenario obstacle_center", self.obstacle_center, (2,), "[m]")
        object.__setattr__(self, "obstacle_center", tuple(center.tolist()))
        for field, unit in (
            ("kp", "[1/s^2]"),
            ("kd", "[1/s]"),
            ("obstacle_radius", "[m]"),
            ("duration", "[s]"),
            ("m1", "[kg]"),
            ("m2", "[kg]"),
            ("l1", "[m]"),
            ("l2", "[m]"),
        ):
            object.__setattr__(
                self, field, positive(f"Scenario {field}", getattr(self, field), unit)
            )
        gravity = real("Scenario gravity", self.gravity, "[m/s^2]", minimum=0.0)
        object.__setattr__(self, "gravity", gravity)


SCENARIOS: dict[str, Scenario] = {
    "paper": Scenario(name="paper"),
    "paper-vertical": Scenario(name="paper-vertical", gravity=G_EARTH),
}


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; an unknown name raises with the list of valid ones."""
    text("scenario", name, f"a scenario name ({', '.join(SCENARIOS)})")
    try:
        return SCENARIOS[name]
    except KeyError:
        raise UnknownNameError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}"
        ) from None
