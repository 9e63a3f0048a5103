"""The person the drone lands on: arm length and heights, changeable between participants.

An HDI study has many participants a day. `user_config(cfg, arm_length_m, height_m)`
returns the config for a new user, checked like a config file (ranges and the relations
between settings: r_s < r_p < r_v, keep-out < r_p): the arm length is the planner's r_p
(paper §IV-E domain 3); the standing height sets the altitude band [elbow, eye]
(§IV-B) by standard anthropometry — the same proportions the simulated user has.
"""

from __future__ import annotations

import math
from typing import Any

from falconryd.config import Config, config_from_mapping, replace, to_mapping
from falconryd.errors import ConfigError

# Elbow and eye height as shares of the standing height (anthropometric tables).
ELBOW_SHARE = 0.63
EYE_SHARE = 0.936
# A standing height outside this is a typo (m).
HEIGHT_RANGE_M = (0.9, 2.4)


def user_config(
    cfg: Config, arm_length_m: float | None = None, height_m: float | None = None
) -> Config:
    """`cfg` with this user's arm length and/or height; ConfigError naming what is wrong."""
    for name, x in (("arm_length_m", arm_length_m), ("height_m", height_m)):
        if x is not None and not (isinstance(x, (int, float)) and math.isfinite(x)):
            raise ConfigError([f"{name} must be a number, got {x!r}"], "user set")
    lo, hi = HEIGHT_RANGE_M
    if height_m is not None and not lo <= height_m <= hi:
        raise ConfigError([f"height_m must be within {lo}–{hi} m, got {height_m}"], "user set")
    changes: dict[str, Any] = {}
    if arm_length_m is not None:
        changes["user.arm_length_m"] = arm_length_m
    if height_m is not None:
        changes["user.elbow_height_m"] = round(ELBOW_SHARE * height_m, 4)
        changes["user.eye_height_m"] = round(EYE_SHARE * height_m, 4)
    # Through the config checks, as a config file would go: a bad value is refused, named.
    return config_from_mapping(to_mapping(replace(cfg, **changes)), "user set")


def user_status(cfg: Config, height_m: float | None, source: str) -> dict[str, Any]:
    """The user block of `status`."""
    u = cfg.user
    return {
        "arm_length_m": u.arm_length_m,
        "height_m": height_m,
        "elbow_height_m": u.elbow_height_m,
        "eye_height_m": u.eye_height_m,
        "source": source,
    }
