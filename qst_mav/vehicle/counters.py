"""What a vehicle refused or noticed: SYS_STATUS's error fields and the exit summary."""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass
class Counters:
    """Counted, never raised: bad input must not end a vehicle."""

    packets: int = 0
    bad_packets: int = 0
    truncated_packets: int = 0
    unsigned_rejected: int = 0
    wrong_target: int = 0
    rejected_controls: int = 0
    unsupported_group: int = 0
    lockstep_mismatch: int = 0
    commands_applied: int = 0
    offboard_losses: int = 0
    denied_commands: int = 0  # a parameter not finite, not whole, or out of range
    unknown_messages: int = 0
    handler_errors: int = 0  # a message whose handling raised (a bug; counted, not fatal)
    arming_refused: int = 0  # a pre-arm check failed
    mode_refused: int = 0  # OFFBOARD without setpoints, or a mode this vehicle lacks
    failsafe_disarms: int = 0  # offboard lost for QST_OBL_DISARM seconds
    ftp_refused: int = 0  # MAVLink FTP requests answered with a NAK (no file server)

    def summary(self) -> str:
        return " ".join(f"{f.name}={getattr(self, f.name)}" for f in fields(self))
