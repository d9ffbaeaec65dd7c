"""``aqf policy card DIR`` (rewrite a policy folder's model card), ``aqf policy migrate DIR`` (rewrite
format-1 metadata as format 2) and ``aqf policy push DIR --repo ID`` (upload it to the Hugging Face
Hub; the one command here that needs the network)."""

from __future__ import annotations

import os
from pathlib import Path

from aqf.cli_args import add_command_group
from aqf.errors import AQFError


def cmd_card(args) -> int:
    from aqf.model.checkpoint import read_policy_meta
    from aqf.model.model_card import write_model_card

    print(f"wrote {write_model_card(args.dir, read_policy_meta(args.dir))}")
    return 0


def cmd_migrate(args) -> int:
    """Every policy folder at or under DIR (a policy, or a run with policy/ and checkpoints/)."""
    from aqf.model.checkpoint import META, migrate_policy

    root = Path(args.dir)
    folders = sorted({p.parent for p in root.rglob(META)}) if root.is_dir() else []
    if not folders:
        raise AQFError(f"'{root}' holds no policy folder (no {META} at or under it)")
    changed = [f for f in folders if migrate_policy(f)]
    for f in changed:
        print(f"migrated {f} (format 1 -> 2; the old metadata is kept as {f / 'aqf_policy.v1.json'})")
    print(f"{len(changed)} of {len(folders)} policy folder(s) migrated; the others already were format 2")
    return 0


def cmd_push(args) -> int:
    """Checks the folder and the card, then hands it to ``HfApi.upload_folder`` (one commit)."""
    from aqf.model.checkpoint import read_policy_meta
    from aqf.model.model_card import CARD, write_model_card

    folder = Path(args.dir)
    meta = read_policy_meta(folder)  # a folder that is not a complete policy is refused before any upload
    if not (folder / CARD).is_file():
        write_model_card(folder, meta)
    if os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes", "on"):
        raise AQFError(
            "the Hub is offline here (HF_HUB_OFFLINE=1, the aqf default); run `HF_HUB_OFFLINE=0 aqf policy push ...`"
        )
    token = Path(args.token_file).read_text().strip() if args.token_file else None
    from huggingface_hub import HfApi

    api = HfApi(token=token)
    try:
        api.create_repo(args.repo, repo_type="model", private=args.private, exist_ok=True)
        info = api.upload_folder(
            repo_id=args.repo,
            folder_path=str(folder),
            repo_type="model",
            commit_message=args.message or f"aqf policy push of {folder.name}",
            ignore_patterns=[".*", "*.tmp"],
        )
    except OSError as exc:  # requests' and huggingface_hub's HTTP errors are OSErrors
        raise AQFError(f"pushing '{folder}' to {args.repo} failed: {exc}") from None
    print(f"pushed {folder} to https://huggingface.co/{args.repo} ({getattr(info, 'oid', None) or 'done'})")
    return 0


def register(sub) -> None:
    psub = add_command_group(
        sub, "policy", "a trained policy folder: card (model card), migrate (old metadata), push (to the Hub)"
    )
    s = psub.add_parser("card", help="(re)write DIR/README.md from the policy's metadata and known numbers")
    s.add_argument("dir", help="a policy folder (RUN/policy)")
    s.set_defaults(func=cmd_card)
    s = psub.add_parser(
        "migrate", help="rewrite format-1 policy metadata (whole run config) as format 2, keeping a backup"
    )
    s.add_argument("dir", help="a policy folder, or a run folder holding policy/ and checkpoints/")
    s.set_defaults(func=cmd_migrate)
    s = psub.add_parser("push", help="upload a policy folder to a Hub model repository (needs the network)")
    s.add_argument("dir", help="a policy folder (RUN/policy)")
    s.add_argument("--repo", required=True, help="the repository id, e.g. me/aqf-tiny-policy")
    s.add_argument("--private", action="store_true", help="create the repository private")
    s.add_argument("--message", default=None, help="the commit message")
    s.add_argument("--token-file", default=None, help="a file holding the Hub token (default: the login's)")
    s.set_defaults(func=cmd_push)
