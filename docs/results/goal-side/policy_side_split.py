"""A trained policy's open-loop direction agreement on the held-out ``move_towards`` rows, split by
whether the instruction names the side itself ("move towards the door on the left", the labeler's
detail form) or only the object (docs/results/goal-side):

    .venv/bin/python docs/results/goal-side/policy_side_split.py RUN/policy VAL_SPLIT OUT.json

The labeled instruction teacher-forced, the medoid of the configured samples (the open-loop
report's rule, :func:`aqf.eval.open_loop.open_loop_scores`); its noise follows these rows' batches,
so the total differs from the full report's ``move_towards`` figure by sampling noise only.
"""

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ce_probe import goal_rows  # noqa: E402  (the same rows and side-word rule as the diagnostic)

from aqf.data.store import load_dataset_dir  # noqa: E402
from aqf.eval.open_loop import open_loop_scores, separation_classes  # noqa: E402
from aqf.model.modeling_vla import load_policy  # noqa: E402
from aqf.model.policy_data import PolicyCollator, PolicyDataset  # noqa: E402
from aqf.model.sequence import SequenceBuilder  # noqa: E402


def main(policy: str, val: str, out: str, seed: int = 0) -> dict:
    torch.set_num_threads(2)
    model = load_policy(policy).model
    table = load_dataset_dir(val)[0]
    idx, _, side = goal_rows(val)
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    ds, coll = PolicyDataset(table, builder), PolicyCollator(builder)
    classes = separation_classes(table, idx)
    groups = ["side_word" if f else "no_side_word" for f in side.tolist()]

    def batches():
        for s in range(0, len(idx), 16):
            b = coll([ds[i] for i in idx[s : s + 16]])
            yield model.encode(b), b["actions"], b["action_mask"], classes[s : s + 16]

    with torch.no_grad():
        scores = open_loop_scores(model, batches(), seed, groups=groups)
    res = {
        "policy": policy,
        "rows": len(idx),
        "direction_agreement": scores["direction_agreement"],
        "by_side_word": scores["direction_agreement_by_template"],
    }
    Path(out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
