# %% [markdown]
# # The product as a library: design, analyse, change a controller by hand, simulate, plot
#
# A plain script with `# %%` cells (VS Code, Jupyter's jupytext, Spyder run it cell by cell).
# Every object is the product's own: the design document, the 90-model set, a `Controller`,
# the simulated AFM. Run it whole with `python examples/notebook.py [OUT_DIR]`; the test
# suite does (tests/plans/test_notebook.py).

# %%
import sys
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures to files; drop this line in an interactive notebook
import matplotlib.pyplot as plt
import numpy as np

from afm.analysis import step_analysis
from afm.design import load_design
from afm.design.document import controller_from_doc, model_from_doc, models_from_doc
from afm.protocols import load_protocol
from afm.protocols.runs import run_protocol
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config

out = Path(sys.argv[1] if len(sys.argv) > 1 else "notebook-out")
out.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## 1. The design of the paper preset
#
# `afm.design.build.run_design(afm.design.spec.load_preset("paper"))` synthesises it (about 25 s on
# two cores: controllers 1 and 2 by multimodel eigenstructure assignment with the Fig. 8 search,
# the compensators, the force PID, the H-infinity baseline). The product ships its result, and
# `tests/synthesis/test_cli.py` proves that the shipped document is what the preset produces;
# loading it keeps this script quick.

# %%
doc = load_design()
models = models_from_doc(doc)
c2 = controller_from_doc(doc.c2)
spec2 = doc.spec.c2.specs
print(f"design {doc.name!r}: c2 of order {c2.order}; {len(models.models)} models")

# %% [markdown]
# ## 2. Controller 2 on the 90 models (exact step responses)

# %%
horizon = 10 * spec2.settling_time_max_s
a = step_analysis(models, c2, horizon_s=horizon)
print(
    f"c2: {a.n_stable}/{a.n_models} stable, worst overshoot {np.nanmax(a.overshoot_pct):.2f} % "
    f"(spec {spec2.overshoot_max_pct:g} %), worst settling {np.nanmax(a.settling_time_s) * 1e3:.2f} ms "
    f"(spec {spec2.settling_time_max_s * 1e3:g} ms)"
)

# %% [markdown]
# ## 3. A controller changed by hand
#
# Half the feedback gain of controller 2 (its output matrix and feedthrough): a softer loop. The
# analysis says what it costs before anything moves.

# %%
soft = replace(c2, Cc=0.5 * c2.Cc, Dcy=0.5 * c2.Dcy, Dcr=0.5 * c2.Dcr, name="c2 at half gain")
b = step_analysis(models, soft, horizon_s=horizon)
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
for label, ctl in (("c2 as designed", c2), (soft.name, soft)):
    res, summary = run_protocol(doc, load_protocol("protocol-ii"), nominal, config, controllers={"c2": ctl})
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
