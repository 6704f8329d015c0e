"""Checkpoints of a whole run (the stacked ``TrainState`` of every seed), kept by orbax's
``CheckpointManager``.

Layout under ``RUN_DIR/checkpoints/``::

    <iteration>/                  orbax's step directory: state/ (TrainState), meta/ (JSON)
    <iteration>.manifest.json     sha256 of every file of <iteration>/, written last

orbax's manager writes each step into a temporary directory and renames it when complete (every
process's shards, synchronised across the processes of a distributed run), keeps the newest
``KEEP`` steps and lists them. What orbax does not do is check the files it reads back: the
manifest, written after the step (write-then-rename too), does. A checkpoint *counts* only once
its manifest exists, so a crash at any moment leaves the previous checkpoint as the newest valid
one; on restore the manifest is checked first, so a truncated or altered file is a one-line
``CheckpointError`` naming the file, never a stack trace or silently wrong numbers.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import jax

from pemjax.host.atomic import write_json

MANIFEST_FORMAT = 1
KEEP = 2  # newest valid checkpoints kept; older ones are deleted after each save


class CheckpointError(RuntimeError):
    """An unreadable, corrupt or mismatched checkpoint; the message says which and what to do."""


def _manifest_path(ckpt_dir: Path, iteration: int) -> Path:
    return Path(ckpt_dir) / f"{iteration}.manifest.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _hash_tree(root: Path) -> Dict[str, str]:
    return {str(p.relative_to(root)): _sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _manager(ckpt_dir: Path, create: bool = False):
    """orbax's manager of ``ckpt_dir``: synchronous saves, the newest ``KEEP`` steps kept, two items
    per step (``state``, ``meta``); ``create`` makes the directory (for a save)."""
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=KEEP, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(ckpt_dir).absolute(), options=options, item_names=("state", "meta"))


def valid_iterations(ckpt_dir: Path) -> List[int]:
    """Iterations that have a complete checkpoint (a step orbax finished + its manifest), ascending."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    with _manager(ckpt_dir) as manager:
        steps = manager.all_steps()
    return sorted(int(s) for s in steps if _manifest_path(ckpt_dir, s).is_file())


def latest(ckpt_dir: Path) -> Optional[int]:
    its = valid_iterations(ckpt_dir)
    return its[-1] if its else None


def save(ckpt_dir: Path, iteration: int, state: Any, meta: Dict[str, Any]) -> Path:
    """Save ``state`` (any pytree of arrays) and JSON ``meta`` as checkpoint ``iteration`` (orbax's
    manager keeps the newest ``KEEP`` steps), then write its manifest. Returns the checkpoint
    directory.

    In a distributed run every process calls this with the same arguments: orbax writes each
    process's shards; process 0 alone removes a leftover, writes the manifest (once all processes
    are done) and drops the manifests of pruned steps, and every process returns only after the
    manifest exists."""
    import orbax.checkpoint as ocp

    from pemjax.host import distributed as dist

    ckpt_dir = Path(ckpt_dir).absolute()
    path = ckpt_dir / str(iteration)
    main = dist.is_main()
    if main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        if path.exists():  # a leftover of a crash before its manifest was written: not a valid checkpoint
            _manifest_path(ckpt_dir, iteration).unlink(missing_ok=True)
            shutil.rmtree(path)
    dist.barrier(f"checkpoint {iteration}: ready")
    with _manager(ckpt_dir, create=True) as manager:   # it lists the steps now on disk, the leftover gone
        manager.save(int(iteration), force=True,
                     args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             meta=ocp.args.JsonSave({**meta, "iteration": int(iteration)})))
        kept = {int(s) for s in manager.all_steps()}
    dist.barrier(f"checkpoint {iteration}: written")
    if main:
        write_json(_manifest_path(ckpt_dir, iteration),
                   {"format": MANIFEST_FORMAT, "iteration": int(iteration), "processes": dist.processes(),
                    "files": _hash_tree(path)}, indent=1, sort_keys=True)
        for m in ckpt_dir.glob("*.manifest.json"):   # the manifests of the steps orbax pruned
            stem = m.name.removesuffix(".manifest.json")
            if stem.isdigit() and int(stem) not in kept:
                m.unlink(missing_ok=True)
    dist.barrier(f"checkpoint {iteration}: manifest")
    return path


def processes_of(ckpt_dir: Path, iteration: int) -> int:
    """How many processes wrote checkpoint ``iteration`` (1 for checkpoints of a single process and
    for manifests older than the field); call after ``verify``."""
    manifest = json.loads(_manifest_path(Path(ckpt_dir), iteration).read_text())
    return int(manifest.get("processes", 1))


def verify(ckpt_dir: Path, iteration: int) -> None:
    """Raise ``CheckpointError`` unless every file listed in the manifest is present and intact."""
    ckpt_dir = Path(ckpt_dir)
    path, mpath = ckpt_dir / str(iteration), _manifest_path(ckpt_dir, iteration)
    hint = _hint(ckpt_dir, iteration)
    try:
        manifest = json.loads(mpath.read_text())
        files = manifest["files"]
        assert manifest["format"] == MANIFEST_FORMAT and manifest["iteration"] == iteration and files
    except (OSError, ValueError, KeyError, TypeError, AssertionError):
        raise CheckpointError(f"checkpoint {path}: manifest {mpath.name} is missing or unreadable; {hint}") from None
    for rel, digest in files.items():
        f = path / rel
        if not f.is_file():
            raise CheckpointError(f"checkpoint {path} is incomplete: {rel} is missing; {hint}")
        if _sha256(f) != digest:
            raise CheckpointError(f"checkpoint {path} is corrupt: {rel} does not match its manifest "
                                  f"(truncated or altered); {hint}")


def _hint(ckpt_dir: Path, iteration: int) -> str:
    older = [i for i in valid_iterations(ckpt_dir) if i < iteration]
    if older:
        return (f"delete {Path(ckpt_dir) / str(iteration)} and {_manifest_path(ckpt_dir, iteration).name} "
                f"to resume from iteration {older[-1]}")
    return "no older checkpoint exists; start a new run"


def restore(ckpt_dir: Path, iteration: int, target: Any) -> Tuple[Any, Dict[str, Any]]:
    """Restore checkpoint ``iteration`` into the structure, shapes, dtypes and shardings of
    ``target`` (a pytree of ``jax.ShapeDtypeStruct``). Verifies the manifest first."""
    import orbax.checkpoint as ocp

    ckpt_dir = Path(ckpt_dir).absolute()
    verify(ckpt_dir, iteration)
    path = ckpt_dir / str(iteration)
    try:
        with _manager(ckpt_dir) as manager:
            out = manager.restore(int(iteration), args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                                          meta=ocp.args.JsonRestore()))
    except Exception as e:  # orbax/tensorstore raise many types; all mean "this is not our state"
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} does not match this run's state ({first}); "
                              f"{_hint(ckpt_dir, iteration)}") from None
    bad = [jax.tree_util.keystr(k) for k, (a, b) in _zip_with_path(out.state, target)
           if a.shape != b.shape or a.dtype != b.dtype]
    if bad:
        raise CheckpointError(f"checkpoint {path} does not match this run's state (shape/dtype of {bad[0]}); "
                              f"{_hint(ckpt_dir, iteration)}")
    return out.state, dict(out.meta)


def _zip_with_path(a, b):
    flat_a = jax.tree_util.tree_flatten_with_path(a)[0]
    flat_b = jax.tree_util.tree_leaves(b)
    return [(k, (x, y)) for (k, x), y in zip(flat_a, flat_b)]


def abstract_like(tree: Any, sharding=None) -> Any:
    """``jax.ShapeDtypeStruct`` leaves for ``tree`` (arrays or shape structs), with ``sharding``
    (default: the first device) so orbax restores straight onto the devices the run uses."""
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)
