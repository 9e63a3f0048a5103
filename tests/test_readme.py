"""The README claims no more than the project's own measurements show."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _goals() -> dict[str, str]:
    """goal → met ('yes' / 'no') from the goals table `falconryd compare` writes."""
    text = (ROOT / "docs" / "results.md").read_text()
    rows = re.findall(r"^\| ([^|]+?) \| [^|]+ \| [^|]+ \| \**(yes|no)\** \|$", text, flags=re.M)
    return {goal.strip(): met for goal, met in rows}


def test_readme_does_not_claim_a_goal_its_results_miss() -> None:
    goals = _goals()
    assert {"lag", "speed ripple / paper's", "10 Hz ripple / paper's"} <= set(goals), goals
    readme = (ROOT / "README.md").read_text().lower()
    claims = {
        "10 Hz ripple / paper's": ("no 10 hz ripple", "without 10 hz ripple"),
        "speed ripple / paper's": ("no ripple", "no speed ripple"),
        "lag": ("no 1 s lag",),
    }
    for goal, phrases in claims.items():
        if goals[goal] == "no":
            said = [p for p in phrases if p in readme]
            assert not said, f"README says {said} but docs/results.md: {goal} not met"
