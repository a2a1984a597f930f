"""The paper preset designed on identified stages: ``python -m tests.identification.designs``.

For the hidden stages of the identification tests and the emulator's
(tests/test_commissioning.py): records from the truth, ``identify``, then
``run_design`` of the paper preset on the identified file (what ``afm design
--preset paper --actuator FILE`` runs). Prints the identified gain box and
what c1 and c2 meet on it: the figures of docs/identification.md.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from afm.design import load_preset, run_design
from afm.design.spec import on_actuator_file
from afm.identification import identify, read_records
from afm.model.actuator import load_actuator
from tests.identification.test_commissioning import STAGE
from tests.identification.test_identify import HIDDEN, _records


def main() -> None:
    stages = {"emulator's (1.2 x resonances, 18-26 nm/V, 0.1 ms)": STAGE, **HIDDEN}
    for name, hidden in stages.items():
        with tempfile.TemporaryDirectory() as d:
            folder = Path(d)
            a = identify(read_records(_records(folder, hidden, seed=7)), load_actuator()).actuator
            path = folder / "identified.json"
            path.write_text(json.dumps(a.model_dump(mode="json")))
            doc = run_design(on_actuator_file(load_preset("paper"), path)).to_document()
        g = a.static_gain_m_per_v
        print(f"{name}: identified gain {g.min * 1e9:.2f}-{g.max * 1e9:.2f} nm/V")
        for line in doc.summary[1:3]:  # c1, c2
            print(f"  {line}")


if __name__ == "__main__":
    main()
