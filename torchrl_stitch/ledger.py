"""Stage results that outlive the machine: the results ledger and the shipped weights.

Both are *stores* (:func:`torchrl_stitch.stages.entry_folder`): a folder per stage, named by
the stage, holding its record (``stage.json``: key, commit, command, seconds) and some of its
files. The runner restores a stage from the stores whose entry holds its key instead of
running it (:func:`torchrl_stitch.stages.decide`).

- The **ledger** (``docs/results/<preset>/``) holds every finished stage's record and the small
  files a report reads (``metrics.json``, ``settings.json``, figures), never a checkpoint or a
  dataset: a stage restored from it alone is *partial*, and is run again only when a stage
  that must run reads its outputs.
- The **pretrained** folder (``pretrained/<preset>/``) holds the weights of the hub stages
  (:data:`SHIPPED`: every perception model and every native stack) with their records, and a
  manifest (``MANIFEST.json``: each file's sha256 and size, each stage's key, commit and
  command), checked on every restore.

    python -m torchrl_stitch.ledger ../runs-full            # export a run's finished stages
    python -m torchrl_stitch.ledger ../runs-full --check    # what an export would change
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from torchrl_stitch.reporting import write_json
from torchrl_stitch.stores import RECORD, entry_folder

REPO = Path(__file__).resolve().parents[1]
"""The checkout holding the package (its ``pretrained/`` and ``docs/results/``)."""
MANIFEST = "MANIFEST.json"
STATUS = "STATUS.md"
"""The ledger's table of its stages (rendered by every export)."""
SHIPPED = {
    "perception": ("model.safetensors", "model.json"),
    "native": ("downstream.safetensors", "downstream.json"),
}
"""The files a hub stage ships, by the kind of stage (its name's first part): the weights
every stage that reads it loads."""
LEDGER_SUFFIXES = (".json", ".png", ".gif", ".md")
"""The files of a stage's folder the ledger keeps (top level only), besides checkpoints: the
records, the figures and a drive's recording (``drive.gif``, the report's video)."""
LEDGER_MAX_BYTES = 1 << 20
"""A file above this size is not kept in the ledger (a recording, a large figure)."""


def ledger_dir(preset: str, repo: str | Path = REPO) -> Path:
    return Path(repo) / "docs" / "results" / preset


def pretrained_dir(preset: str, repo: str | Path = REPO) -> Path:
    return Path(repo) / "pretrained" / preset


def default_stores(preset: str, repo: str | Path = REPO) -> list[Path]:
    """The stores a run of ``preset`` restores from, in order: the shipped weights (checked
    against their manifest, :func:`verify`), then the ledger (those that exist)."""
    stores = [d for d in (pretrained_dir(preset, repo), ledger_dir(preset, repo)) if d.is_dir()]
    for store in stores:
        verify(store)
    return stores


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def ledger_files(folder: Path) -> list[Path]:
    """The files of a stage's folder the ledger keeps: small records and figures, not a
    checkpoint's weights nor its description (a ``.json`` beside a ``.safetensors`` of its
    name), nor the record itself."""
    return sorted(
        f
        for f in folder.iterdir()
        if f.is_file()
        and f.suffix in LEDGER_SUFFIXES
        and f.name != RECORD
        and not f.with_suffix(".safetensors").exists()
        and f.stat().st_size <= LEDGER_MAX_BYTES
    )


def shipped_files(name: str, folder: Path) -> list[Path]:
    """The weights a hub stage ships (:data:`SHIPPED`); none for any other stage."""
    return [folder / f for f in SHIPPED.get(name.split("/")[0], ())]


def finished_stages(root: str | Path, preset: str) -> dict[str, tuple[Path, dict]]:
    """Every finished stage of ``preset`` under ``root`` (a folder whose record ran that
    preset, not one moved aside), by name: its folder and its record."""
    found = {}
    for record_path in sorted(Path(root).rglob(RECORD)):
        folder = record_path.parent
        if ".stale-" in str(folder) or "restored_from" in (record := _read(record_path)):
            continue
        if not _of_preset(folder, record, preset):
            continue
        if record["stage"] in found:
            raise ValueError(
                f"two folders under {root} hold stage {record['stage']}: "
                f"{found[record['stage']][0]} and {folder}"
            )
        found[record["stage"]] = (folder, record)
    return found


def _of_preset(folder: Path, record: dict, preset: str) -> bool:
    """Whether a stage ran for ``preset``: its command names it, or (a dataset, whose command
    names only its size) its folder is ``<dataset>_<preset>[_<action>]``."""
    named = [a.split("=", 1)[1] for a in record["command"] if a.startswith("preset=")]
    if named:
        return named == [preset]
    return folder.name.split("_")[1:2] == [preset]


def export(root: str | Path, preset: str, repo: str | Path = REPO, write: bool = True) -> dict:
    """Copy every finished stage of ``preset`` under ``root`` into the ledger, and the hub
    stages' weights into the pretrained folder with their manifest. A stage that ran from a
    working tree with changes (``+dirty``) or at no recorded commit is refused: a result
    belongs to a commit. Returns what changed: stage name -> ``added`` / ``updated`` /
    ``same``."""
    stages = finished_stages(root, preset)
    dirty = sorted(n for n, (_, r) in stages.items() if not r.get("commit") or "+" in r["commit"])
    if dirty:
        raise ValueError(
            f"stages ran at no commit or at a working tree with changes: {dirty[:5]}"
            f"{' ...' if len(dirty) > 5 else ''}; rerun them from a clean checkout "
            "(a git worktree at a pinned commit)"
        )
    ledger, pretrained = ledger_dir(preset, repo), pretrained_dir(preset, repo)
    manifest_path = pretrained / MANIFEST
    manifest = _read(manifest_path) if manifest_path.exists() else {}
    changes = {}
    for name, (folder, record) in sorted(stages.items()):
        entry = entry_folder(ledger, name)
        old = _read(entry / RECORD) if (entry / RECORD).exists() else None
        same = old is not None and {k: v for k, v in old.items() if k != "complete"} == record
        changes[name] = "added" if old is None else "same" if same else "updated"
        if not write or changes[name] == "same":
            continue
        if entry.exists():
            shutil.rmtree(entry)  # the ledger's copy of an older run of this stage (in git)
        entry.mkdir(parents=True)
        for file in ledger_files(folder):
            shutil.copyfile(file, entry / file.name)
        write_json(entry / RECORD, {**record, "complete": False})
        weights = shipped_files(name, folder)
        if weights:
            shipped = entry_folder(pretrained, name)
            shipped.mkdir(parents=True, exist_ok=True)
            for file in weights:
                shutil.copyfile(file, shipped / file.name)
            write_json(shipped / RECORD, {**record, "complete": True})
            manifest[name] = {
                "key": record["key"],
                "commit": record["commit"],
                "command": record["command"],
                "files": {
                    f.name: {"sha256": sha256(f), "bytes": f.stat().st_size} for f in weights
                },
            }
    if write and manifest:
        write_json(manifest_path, dict(sorted(manifest.items())))
    if write and stages:
        (ledger / STATUS).write_text(status_table(ledger, manifest))
    return changes


def status_table(ledger: Path, manifest: dict) -> str:
    """The ledger's stages as a Markdown table: how long each took, at which commit, and
    whether its weights ship."""
    rows = []
    for record_path in sorted(ledger.glob(f"*/{RECORD}")):
        record = _read(record_path)
        rows.append(
            f"| `{record['stage']}` | {record['seconds'] / 60:.1f} | `{record['commit'][:10]}` "
            f"| {'yes' if record['stage'] in manifest else ''} |"
        )
    total = sum(_read(r)["seconds"] for r in ledger.glob(f"*/{RECORD}")) / 3600
    return "\n".join(
        [
            "# Stages in the ledger",
            "",
            f"{len(rows)} stages, {total:.1f} h of stage time (written by "
            "`python -m torchrl_stitch.ledger`).",
            "",
            "| stage | minutes | commit | weights in pretrained/ |",
            "|---|---|---|---|",
            *rows,
            "",
        ]
    )


def verify(store: str | Path) -> None:
    """Refuse a pretrained store whose files differ from its manifest (a truncated copy, a
    Git LFS pointer in place of the weights), naming the file."""
    store = Path(store)
    if not (store / MANIFEST).exists():
        return
    for name, item in _read(store / MANIFEST).items():
        for file, meta in item["files"].items():
            path = entry_folder(store, name) / file
            if not path.exists() or sha256(path) != meta["sha256"]:
                raise ValueError(
                    f"{path} is not the file {store / MANIFEST} lists (sha256 "
                    f"{meta['sha256'][:12]}..., {meta['bytes']} bytes): restore it from git "
                    "(git checkout -- pretrained) or pass restore=false to train it here"
                )


def _read(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="the run's root (its data/, perception/, stitch/, sac/)")
    parser.add_argument("--preset", default="full")
    parser.add_argument("--repo", default=str(REPO), help="the checkout to export into")
    parser.add_argument("--check", action="store_true", help="say what would change, write none")
    args = parser.parse_args(argv)
    changes = export(args.root, args.preset, args.repo, write=not args.check)
    for status in ("added", "updated", "same"):
        names = [n for n, s in changes.items() if s == status]
        print(f"{len(names)} {status}" + (f": {', '.join(names)}" if names else ""))


if __name__ == "__main__":
    main()
