"""Plant identification: fit arm, motor, wall and payload constants to recorded runs.

`fatjax-identify CONFIG --data FILE --out DIR` (fatjax.identify.cli) replays the plant open loop
from the recorded voltages with multiple shooting (fatjax.identify.replay) and fits the constants
named in the config's [identify] table (fatjax.identify.spec) by Levenberg-Marquardt, with
Gauss-Newton standard errors and an identifiability analysis (fatjax.identify.fit). See
docs/identification.md.

    cfg = load_config("configs/identify_circle.toml")
    spec = parse_identify(cfg)
    rec = load_record("out/circle/trajectory.npz", cfg.n_links, needed_channels(spec))
    ident = identify(make_problem(cfg, spec, rec))
    ident.fitted, ident.unc.se, ident.unc.singular
"""

from fatjax.identify.data import Record, load_record
from fatjax.identify.run import Identification, Problem, identify, make_problem, needed_channels, summary
from fatjax.identify.spec import IdentifySpec, parse_identify

__all__ = [
    "Identification", "IdentifySpec", "Problem", "Record", "identify", "load_record", "make_problem", "needed_channels",
    "parse_identify", "summary",
]
