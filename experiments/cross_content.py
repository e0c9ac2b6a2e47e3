"""Cross-content calibration of the input-novelty exponent for a config (and for the shipped models).

For each content family F of --families (a content or its prefix: `wave` = wave-left-hand, wave-right-hand,
wave-both-hands), a model of --config with the budget and --set overrides is trained on every clip except
F's; alpha_F is the exponent that best predicts its errors on F's clips when the scale is fitted on its own
val split (`novelty.fit_transfer_alpha` via `studies.transfer_alpha`). The mean is what
`imupose evaluate --novelty-alpha` / `experiments/pretrain.py --novelty-alpha` then fix for a model trained on
everything (only the scale is fitted on its val split). Experiment 6d checks the procedure on a content
held out from all of it.

    python experiments/cross_content.py --bank runs/bank-ds2 --workdir runs/exp/cross-pitchroll3 \
        --config pitchroll3 --families wave,walk --budget 800steps --set model.hidden=256
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common
from imupose.apps import hugepages


def main(argv=None) -> dict:
    p = common.parser(__doc__, models=False)
    p.add_argument("--config", default="paper6")
    p.add_argument("--families", default="wave,walk", help="comma-separated content families, one model each")
    a = p.parse_args(argv)
    bank = common.open_bank(a)
    cross = common.cross_content_alpha(a, bank, a.families, a.config)
    rows = [[f, ", ".join(c["contents"]), c["unseen_clips"], c["distance_median_unseen"],
             c["coverage_1sigma_unseen_plain"], c["coverage_1sigma_unseen"], c["alpha"]]
            for f, c in cross["families"].items()]
    table = common.md_table(["family held out", "contents", "clips scored", "input distance (median)",
                             "1σ cov (alpha 0)", "1σ cov (its alpha)", "alpha"], rows)
    table += (f"\n\nMean alpha {cross['alpha']:.3f} ({a.config}); the scale of each row is fitted on that "
              f"model's val split. Use it with `--novelty-alpha {cross['alpha']:.3f}`.")
    res = {"bank": common.bank_info(bank, a), "config": a.config, "cross_content": cross}
    common.write_results(a, "cross_content", res, table)
    return res


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
