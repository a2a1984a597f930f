"""What the operator reads: units, labels, colours and error messages.

The API speaks SI (m, V, s, Hz); the operator thinks in nm and um, and in
the paper's words ("Controller 2", "Force control"). Every conversion and
every wording lives here, in pure functions, so that all panels say the
same thing the same way and ``tests/ui`` can check it.
"""

from __future__ import annotations

import html
from typing import Literal

from afm_shared.units import NM, UM, format_length

ForceRegion = Literal["free", "attractive", "contact", "crash"]

#: colours used everywhere (CSS); the 3D scene uses the RGB tuples below
BLUE, ORANGE, PURPLE, GREEN, RED, GREY, TEAL, YELLOW = (
    "#1c7ed6",
    "#e8590c",
    "#9c36b5",
    "#2f9e44",
    "#e03131",
    "#868e96",
    "#0c8599",
    "#f08c00",
)

#: loop modes as the operator reads them, with the colour of their badge
MODE_STYLE: dict[str, tuple[str, str]] = {
    "retracted": ("Retracted", GREY),
    "approaching": ("Approaching the sample", BLUE),
    "landing": ("Landing: characterising the force region", ORANGE),
    "in_contact_region": ("Landed: controller 2 holds the tip", GREEN),
    "force_control": ("Force control", PURPLE),
    "sweeping": ("Force-distance sweep", TEAL),
    "identifying": ("Identification experiments", TEAL),
    "retracting": ("Retracting", YELLOW),
    "fault": ("Fault: tip retracted", RED),
    "offline": ("Instrument offline", RED),
}

#: online controllers (LoopState.online_controller and the telemetry codes)
CONTROLLER_STYLE: dict[str, tuple[str, str]] = {
    "c1": ("Controller 1", BLUE),
    "c2": ("Controller 2", ORANGE),
    "force": ("Force control", PURPLE),
    "none": ("none", GREY),
}

#: the two positions of the paper's Fig. 20a selector, and their API names
SELECTOR_LABELS: dict[str, str] = {"controller2": "Controller 2", "force": "Force control"}
SELECTOR_POSITIONS: dict[str, str] = {label: pos for pos, label in SELECTOR_LABELS.items()}

#: force regions: label, CSS colour, RGB for the 3D probe
REGION_STYLE: dict[ForceRegion, tuple[str, str, tuple[int, int, int]]] = {
    "free": ("free space", BLUE, (70, 130, 200)),
    "attractive": ("attractive force region", YELLOW, (245, 160, 20)),
    "contact": ("contact", RED, (224, 49, 49)),
    "crash": ("crash limit", "#862e9c", (134, 46, 156)),
}


def length(value_m: float | None) -> str:
    """A length for display: nm below 1 um, um above; a dash when unknown."""
    return "-" if value_m is None else format_length(value_m)


def nm(value_m: float) -> float:
    """Metres to nanometres (plots are in nm: the fine stage travels 1.5 um)."""
    return value_m / NM


def um(value_m: float) -> float:
    return value_m / UM


def hz(value_hz: float | None) -> str:
    return "-" if value_hz is None else f"{value_hz:+.3f} Hz"


def volts(value_v: float | None) -> str:
    return "-" if value_v is None else f"{value_v:.2f} V"


def voltage_jump(jump_v: float) -> str:
    """Switch jumps are millivolts or less: in V they would all read 0.00."""
    return f"{jump_v * 1e3:.2f} mV"


def mode_label(mode: str | None) -> str:
    return MODE_STYLE.get(mode or "", (mode or "unknown", GREY))[0]


def controller_label(name: str | None) -> str:
    return CONTROLLER_STYLE.get(name or "none", (name or "none", GREY))[0]


def badge(text: str, colour: str) -> str:
    """An inline coloured label (``text`` is escaped)."""
    return (
        f'<span style="background:{colour};color:white;border-radius:4px;padding:1px 6px;'
        f'font-weight:600;white-space:nowrap">{html.escape(text)}</span>'
    )


def region_label(region: ForceRegion) -> str:
    return REGION_STYLE[region][0]


# --- errors -----------------------------------------------------------------------------------

#: API field names as the operator knows them (for 422 messages)
FIELD_LABELS = {
    "delta_f_hz": "Delta-f setpoint",
    "omega_rad_s": "angular frequency",
    "amplitude_m": "amplitude",
    "cycles": "cycles",
    "center_m": "centre",
    "position": "selector position",
    "design_id": "design",
    "preset": "preset",
    "protocol": "protocol",
}


def _location(loc: list) -> str:
    parts = [str(p) for p in loc if p != "body"]
    if len(parts) == 1 and parts[0] in FIELD_LABELS:
        return FIELD_LABELS[parts[0]]
    return ".".join(parts) or "request"


def describe_failure(status: int, body: object) -> str:
    """One operator-readable sentence for a refused or failed request.

    ``body`` is the decoded JSON body (the backend's ``ErrorResponse`` or
    ``ValidationErrorResponse``), or its text when it was not JSON.

    >>> describe_failure(409, {"detail": "the tip is not landed"})
    'Refused: the tip is not landed.'
    >>> describe_failure(422, {"detail": [{"loc": ["body", "delta_f_hz"], "msg": "too low", "type": "x"}]})
    'Invalid value: Delta-f setpoint: too low.'
    """
    detail = body.get("detail") if isinstance(body, dict) else None
    if status == 422:
        if isinstance(detail, list) and detail:
            problems = [
                f"{_location(p.get('loc', []))}: {p.get('msg', 'invalid')}" for p in detail if isinstance(p, dict)
            ]
            return _sentence("Invalid value: " + "; ".join(problems))
        message = body.get("message") if isinstance(body, dict) else None
        return _sentence(f"Invalid value: {message or detail or body}")
    text = detail if isinstance(detail, str) else (body if isinstance(body, str) and body else None)
    if status == 401:
        return _sentence(
            f"The backend refused this UI's operator token ({text or 'unauthorised'}); "
            "start the UI with AFM_OPERATOR_TOKEN or --token-file"
        )
    if status == 409:
        return _sentence(f"Refused: {text or 'not possible now'}")
    if status == 404:
        return _sentence(f"Not found: {text or 'unknown id'}")
    if status == 503:
        return _sentence(f"The instrument is not available: {text or 'service unavailable'}")
    if status >= 500:
        return _sentence(f"The backend failed (HTTP {status}): {text or 'internal error'}")
    return _sentence(f"Request refused (HTTP {status}): {text or 'no reason given'}")


def _sentence(text: str) -> str:
    text = text.strip()
    return text if text.endswith((".", "!", "?")) else text + "."
