"""Share a checkpoint (.pt) or dataset (.tsd) through the Hugging Face Hub, or a folder hub.

`push FILE --repo OWNER/NAME` uploads the file with a model / dataset card generated from what
the file records and a manifest of its hashes; `pull OWNER/NAME --out FILE` fetches it and
verifies the hashes and the file itself before writing --out. `--to DIR` / `--from DIR` use a
plain folder with the Hub repo's files instead of the network (huggingface_hub has no local
backend). Needs the `hub` extra: pip install 'toolstudio[hub]'. docs/model.md, "Sharing".
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    push = sub.add_parser("push", help="push a .pt checkpoint or .tsd dataset to a repo")
    push.add_argument("file", type=Path, help="the checkpoint (.pt) or dataset (.tsd)")
    push.add_argument("--repo", required=True, help="repo id OWNER/NAME")
    push.add_argument("--to", type=Path, help="a folder hub instead of the network (default: Hub)")
    push.add_argument("--force", action="store_true", help="replace the repo in a folder hub")
    pull = sub.add_parser("pull", help="pull a checkpoint or dataset and verify its hashes")
    pull.add_argument("repo", help="repo id OWNER/NAME")
    pull.add_argument("--out", type=Path, required=True, help="file to write (.pt or .tsd)")
    pull.add_argument("--from", dest="source", type=Path, help="a folder hub (default: Hub)")
    pull.add_argument("--force", action="store_true", help="replace an existing --out")


def run(args: argparse.Namespace) -> int:
    from toolstudio.cli import UserError

    if args.action == "push" and not Path(args.file).is_file():  # the first thing to fix
        raise UserError(f"no file at {args.file}; give the model or dataset to push")
    if importlib.util.find_spec("huggingface_hub") is None:
        raise UserError("hub needs huggingface_hub: pip install 'toolstudio[hub]'")
    from toolstudio.hub import HubError, pull, push

    try:
        if args.action == "push":
            where = push(args.file, args.repo, to=args.to, force=args.force)
            print(f"pushed {args.file} to {where}")
        else:
            out = pull(args.repo, args.out, source=args.source, force=args.force)
            print(f"pulled {args.repo} to {out} (sha256 and content verified)")
    except HubError as exc:
        raise UserError(str(exc)) from exc
    return 0
