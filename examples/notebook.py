# %% [markdown]
# # The product as a library: design, analyse, change a controller by hand, simulate, plot
#
# A plain script with `# %%` cells (VS Code, Jupyter's jupytext, Spyder run it cell by cell).
# Every object is the product's own: the hybrid controller (`HybridController`: controllers 1
# and 2, compensators, force PID), the 90-model set, a `Controller`, the simulated AFM; the
# short way in is the four functions of `afm` (`synthesise`, `analyse`, `simulate`, `sweep`).
# Run it whole with `python examples/notebook.py [OUT_DIR] [--synthesise]`; the test suite does,
# synthesising (tests/test_notebook.py).

# %%
import sys
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures to files; drop this line in an interactive notebook
import matplotlib.pyplot as plt
import numpy as np

import afm
from afm.design import HybridController, load_design
from afm.design.document import model_from_doc, models_from_doc
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config

args = [a for a in sys.argv[1:] if a != "--synthesise"]
synthesise = "--synthesise" in sys.argv[1:]  # in a notebook: set it by hand
out = Path(args[0] if args else "notebook-out")
out.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## 1. The design of the paper preset
#
# `afm.synthesise("paper")` synthesises it (about 12 s on two cores: controllers 1 and 2 by
# multimodel eigenstructure assignment with the Fig. 8 search, the compensators, the force PID,
# the H-infinity baseline) and returns the `HybridController`. The product ships its result, and
# `tests/design/test_cli.py` proves that the shipped document is what the preset produces:
# without `synthesise`, the script reads it instead.

# %%
hybrid = afm.synthesise("paper") if synthesise else HybridController.from_document(load_design())
doc = hybrid.document
models = models_from_doc(doc)
c2 = hybrid.c2
spec2 = doc.spec.c2.specs
how = "synthesised" if synthesise else "read from the shipped document"
print(f"design {doc.name!r} ({how}): c2 of order {c2.order}; {len(models.models)} models")

# %% [markdown]
# ## 2. Controller 2 on the 90 models (exact step responses)

# %%
a = afm.analyse("c2", hybrid)  # over 10 settling-time specs
print(
    f"c2: {a.n_stable}/{a.n_models} stable, worst overshoot {np.nanmax(a.overshoot_pct):.2f} % "
    f"(spec {spec2.overshoot_max_pct:g} %), worst settling {np.nanmax(a.settling_time_s) * 1e3:.2f} ms "
    f"(spec {spec2.settling_time_max_s * 1e3:g} ms)"
)

# %% [markdown]
# ## 3. A controller changed by hand
#
# Half the feedback gain of controller 2 (its output matrix and feedthrough): a softer loop, in a
# hybrid controller of its own. The analysis says what it costs before anything moves.

# %%
soft = replace(c2, Cc=0.5 * c2.Cc, Dcy=0.5 * c2.Dcy, Dcr=0.5 * c2.Dcr, name="c2 at half gain")
mine = replace(hybrid, c2=soft)
print(f"changed by hand: {mine.changed_by_hand()}")
b = afm.analyse("c2", mine)
print(
    f"{soft.name}: {b.n_stable}/{b.n_models} stable, worst overshoot {np.nanmax(b.overshoot_pct):.2f} %, "
    f"worst settling {np.nanmax(b.settling_time_s) * 1e3:.2f} ms"
)

# %% [markdown]
# ## 4. Protocol II on the nominal model, every nonlinear effect on, with the hand-made controller 2

# %%
nominal = model_from_doc(doc.c2.nominal)
config = load_sim_config()
runs = {}
for label, design in (("c2 as designed", hybrid), (soft.name, mine)):
    res, summary = afm.simulate("protocol-ii", design, model=nominal, config=config)
    runs[label] = res
    margin = summary["margin_m"]
    print(
        f"{label}: {summary['final_state']}, detection at {summary['detection_time_s']:.2f} s, "
        f"margin to touching {margin * 1e9:.2f} nm"
    )

# %% [markdown]
# ## 5. The two landings

# %%
fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
for label, res in runs.items():
    r = res.records
    ax1.plot(r[:, kn.C_T], r[:, kn.C_ZTRUE] * 1e9, lw=0.8, label=label)
    ax2.plot(r[:, kn.C_T], r[:, kn.C_DF], lw=0.8, label=label)
ax1.set_ylabel("z (nm)")
ax2.set_ylabel("Delta-f (Hz)")
ax2.set_xlabel("time (s)")
ax2.axhline(-0.4, color="0.5", ls=":", lw=0.8)
ax1.legend()
fig.tight_layout()
fig.savefig(out / "landings.png", dpi=100)
print(f"figure: {out / 'landings.png'}")
