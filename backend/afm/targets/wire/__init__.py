"""The loop-target wire ``afm-target/1``: framing, messages, one connection object.

The backend (:class:`afm.targets.remote.RemoteTarget`) and a real-time
target (a board, or :mod:`afm.targets.emulator`) talk over one TCP
connection; ``docs/target-protocol.md`` is the reference and this package its
executable form, used by both ends:

- :mod:`~afm.targets.wire.framing`: frames (4-byte big-endian length, one
  msgpack map), arrays (little-endian float64), the wire's limits and timing
  constants, its errors;
- :mod:`~afm.targets.wire.messages`: every message as a pydantic model, and
  :func:`parse`, which validates what arrives;
- :mod:`~afm.targets.wire.connection`: :class:`Connection`, sending and
  receiving frames on a socket, the counts the watchdogs read, the hello check.

Their public names are re-exported here: both ends write ``from afm.targets import
wire`` and ``wire.Ack``, ``wire.HEARTBEAT_S``.
"""

from afm.targets.wire.connection import POLL_S, Connection, read_hello
from afm.targets.wire.framing import (
    CAPABILITIES,
    HANDSHAKE_TIMEOUT_S,
    HEADER,
    HEARTBEAT_S,
    LINK_TIMEOUT_S,
    MAX_BAD_MESSAGES,
    MAX_BLOCK_SAMPLES,
    MAX_FRAME_BYTES,
    MAX_ORDER,
    PROTOCOL_VERSION,
    SEND_TIMEOUT_S,
    WATCHDOG_S,
    WIRE_DTYPE,
    FrameDecoder,
    FrameTooLarge,
    VersionMismatch,
    WireError,
    decode,
    encode,
    pack_array,
)
from afm.targets.wire.messages import (
    COMMANDS,
    TO_BACKEND,
    TO_TARGET,
    Ack,
    BackendHello,
    Bye,
    ControllerUpload,
    Error,
    Event,
    EventBody,
    ForcePidUpload,
    ForceSetpoint,
    Land,
    LoopStatsMsg,
    Matrix,
    Ping,
    Refused,
    Retract,
    SafetyUpload,
    Selector,
    StartSweep,
    State,
    SupervisorUpload,
    SweepBlock,
    SweepDone,
    TargetHello,
    Telemetry,
    Upload,
    parse,
)
