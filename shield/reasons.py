"""The shield's verdict reasons (no heavy imports: the decision record and ``sim`` use them)."""

from __future__ import annotations

from enum import StrEnum


class ShieldReason(StrEnum):
    """What the shield did with the proposed action."""

    KEPT = "kept"
    """A check trajectory was safe: the proposed action is executed."""
    OVERRIDDEN = "overridden"
    """Every check trajectory was unsafe and a cheaper first action was found."""
    NO_SAFER = "no_safer"
    """Every check trajectory was unsafe and none was cheaper than the proposed action's."""
    REVERTED_NOOP = "reverted_noop"
    """The cheapest was the no-op and ``revert_noop`` executes the proposed action."""
    DEADLINE = "deadline"
    """The time budget ended before one horizon step: the proposed action, unchecked."""
    NOT_FINITE = "not_finite"
    """A rollout output (SDM, cost, imagined policy) was not finite: no verdict; the runtime
    holds with a fault."""
    NO_ALTITUDE = "no_altitude"
    """The shield enforces an altitude envelope and the base altitude was missing or not
    finite: no verdict; the runtime holds with a fault."""
    NO_ALLOWED = "no_allowed"
    """A rule (the altitude envelope, the water rule) bars every evaluated action: the action
    that holds the horizontal position is executed (the hover, or the climb or descent back
    into the envelope), with no model judged."""
    NO_POSE = "no_pose"
    """The shield enforces the water rule and the base pose was not finite: no verdict; the
    runtime holds with a fault."""
