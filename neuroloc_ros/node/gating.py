"""Gating: which predicted poses are plausible enough to publish, as pure functions of the poses.

A frame is rejected when its confidence is below `min_confidence` (frames refined against a site
map, whose confidence comes from the PnP covariance, and a refinement's fallbacks, whose NeuroLoc
pose is unverified and has confidence 0; models with a calibrated uncertainty; frames without a
confidence skip the check), or when it lies further from the last accepted pose than the robot can have
moved since: `max_jump_m + max_speed_mps * dt` metres, `max_jump_deg + max_turn_dps * dt` degrees,
with dt the time between the two frames' stamps. Frames are ordered by stamp: one stamped before
1970 is rejected, and one not newer than the last accepted pose (`stale`) is rejected while a
motion check is on (served while both are off); neither ever becomes the anchor. The allowance
grows while frames are rejected, so the gate lets the pose go after a wrong anchor once enough time
has passed; `Gate.reset` (after a relocalization) drops the anchor at once. The node, bag-eval and
replay share this one gate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from msg_adapters.pose import rotation_error_deg

__all__ = ["Gate", "GateSettings", "Verdict", "gate_trajectory"]


class GateSettings(NamedTuple):
    """The thresholds; a zero min_confidence, max_jump_m or max_jump_deg switches that check off."""

    min_confidence: float = 0.1
    max_jump_m: float = 0.5
    max_jump_deg: float = 20.0
    max_speed_mps: float = 1.0
    max_turn_dps: float = 60.0


class Verdict(NamedTuple):
    """The gate's answer for one frame: the failed check (confidence, stamp, stale, jump, turn) and why."""

    accepted: bool
    check: str = ""
    reason: str = ""


class Gate:
    """Remembers the last accepted pose; `check` decides on the next frame and accepts it if it passes."""

    def __init__(self) -> None:
        self._anchor: tuple[float, np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the last accepted pose: the next frame is judged on its confidence alone."""
        self._anchor = None

    def check(
        self,
        settings: GateSettings,
        stamp_s: float,
        position: np.ndarray,
        wxyz: np.ndarray,
        confidence: float | None,
    ) -> Verdict:
        """Accept or reject the frame stamped `stamp_s` (seconds); an accepted frame becomes the anchor."""
        if settings.min_confidence > 0.0 and confidence is not None and confidence < settings.min_confidence:
            return Verdict(
                False,
                "confidence",
                f"confidence {confidence:.2f} < min_confidence {settings.min_confidence:.2f}",
            )
        if not (math.isfinite(stamp_s) and stamp_s >= 0.0):
            return Verdict(False, "stamp", f"stamp {stamp_s} s is not a time (not finite or before 1970)")
        if self._anchor is not None:
            anchor_stamp, anchor_position, anchor_wxyz = self._anchor
            dt = stamp_s - anchor_stamp
            if dt <= 0.0:
                if settings.max_jump_m > 0.0 or settings.max_jump_deg > 0.0:
                    return Verdict(
                        False,
                        "stale",
                        f"stamp {stamp_s:.9f} s is not newer than the last accepted pose's "
                        f"{anchor_stamp:.9f} s",
                    )
                return Verdict(True)  # no motion check is on: served, but the anchor stays the newest
            allowed_m = settings.max_jump_m + settings.max_speed_mps * dt
            jump_m = float(np.linalg.norm(np.asarray(position) - anchor_position))
            if settings.max_jump_m > 0.0 and jump_m > allowed_m:
                return Verdict(
                    False, "jump", f"jump {jump_m:.2f} m > {allowed_m:.2f} m allowed after {dt:.2f} s"
                )
            allowed_deg = settings.max_jump_deg + settings.max_turn_dps * dt
            jump_deg = float(rotation_error_deg(anchor_wxyz, wxyz))
            if settings.max_jump_deg > 0.0 and jump_deg > allowed_deg:
                return Verdict(
                    False, "turn", f"turn {jump_deg:.1f} deg > {allowed_deg:.1f} deg allowed after {dt:.2f} s"
                )
        self._anchor = (stamp_s, np.array(position, dtype=np.float64), np.array(wxyz, dtype=np.float64))
        return Verdict(True)


def gate_trajectory(
    settings: GateSettings,
    stamps_ns: np.ndarray,
    position_N3: np.ndarray,
    wxyz_N4: np.ndarray,
    confidence_N: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) bool: which frames the node's gate accepts when they arrive in stamp order."""
    gate, accepted = Gate(), np.zeros(len(stamps_ns), dtype=bool)
    for i in np.argsort(stamps_ns, kind="stable"):
        confidence = None if confidence_N is None else float(confidence_N[i])
        verdict = gate.check(settings, float(stamps_ns[i]) * 1e-9, position_N3[i], wxyz_N4[i], confidence)
        accepted[i] = verdict.accepted
    return accepted
