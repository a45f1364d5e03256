"""Temporal Siamese training (eqs. 1-5 on Table I), seeded, resumable, optionally distributed.

One optimizer step sees ``batch * accum`` pairs per process; both frames of every pair go
through the same network (the two Siamese branches share weights), so one step counts
``2 * batch * accum * world`` image passes. Training stops at ``--passes``.

- w (background weight of eq. 2) moves linearly from ``--w-start`` to 0.01 over the first
  ``--ramp`` steps. Two traps, both measured on this data: with w = 0.01 from step 0 the last
  ReLU can die (all zero); with a ramp from 0 every pixel is pushed past H = 1 within ~150
  steps, where P = min(H, 1) has zero gradient, and the output freezes all-on (97 % of the
  background at H >= 1 after 60k passes). The default start, 'balanced' (target/background
  pixel ratio of the bank, ~0.024 here), gives an undiscriminating network no net push either
  way while it learns features.
- Dead-output detection after the ramp, at every checkpoint and before the final save: an
  all-zero, zero-recall or saturated (background at H >= 1 beyond ``--max-saturated``) model
  raises :class:`DeadOutput` (exit status 3) and no final.pt is written.
- Data order is a pure function of (seed, epoch, rank), and the checkpoint stores the position
  (epoch, pair offset) plus model, optimizer and RNG state: ``--resume`` continues exactly.
- ``--engine fast`` (default) computes the network in a CPU-friendly layout
  (:func:`model.train_forward`: the same function and gradients from the same parameters, so
  checkpoints and export are unchanged); ``reference`` runs the plain modules, as every run before
  it did. ``scripts/bench_train`` times the two.
- ``--heap keep`` (default) keeps freed memory in the process instead of handing it back to the
  kernel (glibc: no mmap for large blocks, no trimming): a step allocates several activations of
  tens of MB (conv1's 16-position GEMM output alone is 56 MB at batch 32 pairs), and as fresh
  mmap pages each was zero-filled by the kernel on first touch, every step. Measured on this
  2-core machine, batch 32 pairs: 1.30x more passes per second (``scripts/bench_train``, 2
  threads, 310.8 -> 402.8), and each campaign run (one thread, both running) 150-180 -> 208-227.
  ``default`` leaves the allocator alone (the trainer as it was before).
- ``--warmup P``: the first P image passes use the logistic warm-up loss of ``losses.py`` instead
  of eq. 3 (eq. 4 throughout), with the final w as its background weight; the w ramp of eq. 3
  starts where the warm-up ends. The meta and the model card record it.
- ``--bank-every P``: a fresh data bank every P image passes (bank seed ``bank_seed + k`` for the
  k-th), so a long run does not repeat the same pairs; the next bank is rendered in a niced
  background process while the current one trains. The bank index follows from the step, so
  ``--resume`` stays exact.
- SIGTERM or SIGINT (``scripts/campaign stop``, a session ending) writes the checkpoint after
  the step in hand and exits with status 4 (no final.pt); ``--resume`` carries on.
- Under ``torchrun`` (WORLD_SIZE > 1): DistributedDataParallel (gloo on CPU, nccl on CUDA), each
  rank a disjoint shard of the bank, rank 0 alone writes checkpoints and logs.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import os
import random
import re
import sys
import time
import typing
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from . import inject, losses, paths
from .model import FollowerNet, TrainView

EXIT_DEAD = 3
EXIT_STOPPED = 4  # SIGTERM/SIGINT: checkpoint written, no final.pt (resume with --resume)
DEAD_RECALL = 0.005  # recall at P >= 0.5 below this after the ramp counts as dead
MAX_SATURATED = 0.95  # background fraction at H >= 1 that counts as the (stuck) all-on state
SATURATED_STRIKES = 3  # consecutive checkpoint checks over MAX_SATURATED before aborting
W_START_DEFAULT = "balanced"


class DeadOutput(RuntimeError):
    """The network's output died (all zero, or no target pixel reaches 0.5), or it is stuck
    saturated (H >= 1 on nearly all background pixels, where the clipped loss has no gradient)."""


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ws", type=float, default=losses.WS_DEFAULT, help="Siamese weight w_s")
    p.add_argument("--w", type=float, default=losses.W_DEFAULT, help="final background weight w")
    p.add_argument("--passes", type=int, required=True, help="image passes (both branches)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="run folder, e.g. out/runs/NAME")
    p.add_argument("--fold", type=int, default=-1, help="hold out greenscreen block K (0-3)")
    p.add_argument("--batch", type=int, default=32, help="pairs per micro-batch per process")
    p.add_argument("--accum", type=int, default=1, help="micro-batches per optimizer step")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-final", type=float, default=None,
                   help="cosine decay of the learning rate from --lr to this over --passes "
                        "(default: constant --lr)")
    p.add_argument("--lr-drop-at", type=int, default=None,
                   help="image passes after which the learning rate (cosine or constant) is "
                        "multiplied by --lr-drop (default: never)")
    p.add_argument("--lr-drop", type=float, default=0.3, help="factor of --lr-drop-at")
    p.add_argument("--ramp", type=int, default=300, help="optimizer steps of the w ramp")
    p.add_argument("--w-start", default=W_START_DEFAULT,
                   help="w at step 0 of the ramp: a number, or 'balanced' (target/background "
                        "pixel ratio of the training bank)")
    p.add_argument("--max-saturated", type=float, default=MAX_SATURATED,
                   help="abort when this fraction of validation background pixels has H >= 1 "
                        f"at {SATURATED_STRIKES} checkpoints in a row after the ramp, or at the "
                        "end (the all-on trap); 1 disables")
    p.add_argument("--bank-pairs", type=int, default=20000)
    p.add_argument("--size", type=parse_size, default=(96, 72),
                   help="model input WxH the bank is rendered at (default 96x72)")
    p.add_argument("--bank-seed", type=int, default=None, help="bank seed (default: --seed)")
    p.add_argument("--portrait-frac", type=float, default=0.0,
                   help="share of scenes with a near person's head and shoulders as a hard negative "
                        "(clutter.Portrait; default 0)")
    p.add_argument("--portraits-from-bank", type=int, default=0, metavar="K",
                   help="banks K, K+1, ... get --portrait-frac; earlier ones none (default 0: every bank)")
    p.add_argument("--bank-set", action="append", default=[], metavar="FIELD=VALUE", type=parse_bank_set,
                   help="override a field of every bank's inject.BankSpec, e.g. camera_looks=false or "
                        "frac_indoor=0 (repeatable; for recipe A/B runs; the field joins the bank's cache key)")
    p.add_argument("--bank-set-from-bank", type=int, default=0, metavar="K",
                   help="--bank-set applies to banks K, K+1, ... only (default 0: every bank): a recipe "
                        "change mid-run that leaves the banks already trained on as they were")
    p.add_argument("--bank-change", action="append", default=[], metavar="K:FIELD=VALUE", type=parse_bank_change,
                   help="from bank K on, FIELD=VALUE on top of --bank-set (repeatable; a later change of "
                        "a field wins): a recipe change mid-run that leaves the banks before K as they were")
    p.add_argument("--procedural-only", action="store_true",
                   help="bank from the procedural renderer only (no authors' data needed)")
    p.add_argument("--checkpoint-every", type=float, default=60.0, help="seconds")
    p.add_argument("--log-every", type=int, default=10, help="optimizer steps")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--init", type=Path, default=None,
                   help="start from the weights of a trained run (final.pt or checkpoint.pt) or of an "
                        "exported model (.onnx) with a fresh optimizer: a fine-tune, e.g. towards a larger --w")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    p.add_argument("--engine", choices=("fast", "reference"), default="fast",
                   help="fast: the CPU-friendly layout of the same network (model.train_forward); "
                        "reference: the plain modules")
    p.add_argument("--heap", choices=("keep", "default"), default="keep",
                   help="keep: freed memory stays in the process (no page faults per step); "
                        "default: the C allocator's own settings")
    p.add_argument("--warmup", type=int, default=0,
                   help="image passes of the logistic warm-up loss before eqs. 1-5 (0: none)")
    p.add_argument("--bank-every", type=int, default=0,
                   help="image passes per data bank; a new bank seed after each (0: one bank)")
    p.add_argument("--no-progress", action="store_true")


def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' (multiples of 8, the network's stride) -> (w, h)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected WxH, e.g. 96x72") from None
    if w <= 0 or h <= 0 or w % 8 or h % 8:
        raise argparse.ArgumentTypeError(f"size {text!r}: W and H must be positive multiples of 8")
    return w, h


_BANK_SET_FIELDS = {name: kind for name, kind in typing.get_type_hints(inject.BankSpec).items()
                    if name not in ("n_pairs", "seed", "out_w", "out_h", "version", "keying_version")}


def parse_bank_set(text: str) -> tuple[str, bool | int | float]:
    """'FIELD=VALUE' for --bank-set: a bool, int or float field of inject.BankSpec."""
    name, sep, value = text.partition("=")
    kind = _BANK_SET_FIELDS.get(name.strip())
    if not sep or kind is None:
        raise argparse.ArgumentTypeError(f"--bank-set {text!r}: FIELD=VALUE with FIELD one of {sorted(_BANK_SET_FIELDS)}")
    v = value.strip().lower()
    try:
        if kind is bool:
            if v not in ("true", "false", "1", "0"):
                raise ValueError(v)
            return name.strip(), v in ("true", "1")
        return name.strip(), kind(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--bank-set {text!r}: {value!r} is not a {kind.__name__}") from None


def bank_spec(args: argparse.Namespace, index: int = 0) -> inject.BankSpec:
    """The spec of the run's ``index``-th bank (seed ``bank_seed + index``)."""
    seed = (args.seed if args.bank_seed is None else args.bank_seed) + index
    w, h = getattr(args, "size", (inject.OUT_W, inject.OUT_H))
    if args.procedural_only:
        return inject.BankSpec(n_pairs=args.bank_pairs, seed=seed, frac_procedural=1.0, out_w=w, out_h=h)
    portraits = getattr(args, "portrait_frac", 0.0) if index >= getattr(args, "portraits_from_bank", 0) else 0.0
    spec = inject.BankSpec(n_pairs=args.bank_pairs, seed=seed, out_w=w, out_h=h, portrait_frac=portraits)
    if index >= getattr(args, "bank_set_from_bank", 0):
        spec = dataclasses.replace(spec, **dict(getattr(args, "bank_set", [])))
    changes = dict(change for k, change in getattr(args, "bank_change", []) if index >= k)
    return dataclasses.replace(spec, **changes) if changes else spec


def parse_bank_change(text: str) -> tuple[int, tuple[str, bool | int | float]]:
    """'K:FIELD=VALUE' for --bank-change: a bank index K >= 0 and a --bank-set override."""
    k, sep, rest = text.partition(":")
    try:
        index = int(k)
    except ValueError:
        index = -1
    if not sep or index < 0:
        raise argparse.ArgumentTypeError(f"--bank-change {text!r}: K:FIELD=VALUE with K a bank index >= 0")
    return index, parse_bank_set(rest)


def _lock_is_stale(lock: Path) -> bool:
    """A lock whose owner (the pid written in it) is gone, one older than three hours, or one
    still empty a minute after it was made (its owner died between creating it and writing its
    pid: a session ended there once, and both campaign runs then waited on it for 3 hours)."""
    try:
        pid = int(lock.read_text().strip() or "0")
        age = time.time() - lock.stat().st_mtime
    except (FileNotFoundError, ValueError):
        return False  # just released, or being written: look again
    if age > 3 * 3600:
        return True
    if pid <= 0:
        return age > 60
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def shared_bank(spec: inject.BankSpec, need_greenscreen: bool, progress: bool = False,
                workers: int = 1) -> inject.Bank:
    """The bank from the cache, rendered once among the runs that share it (the Siamese model
    and its baseline): the first takes a lock file next to the cache file (holding its pid), the
    others wait for the bank to appear. A lock whose process is gone (killed mid-build) or that
    is older than three hours is taken over."""
    target = inject.bank_path(spec)
    if not need_greenscreen or target.is_file():
        return inject.load_or_build(spec, progress=progress, need_greenscreen=need_greenscreen)
    paths.ensure_dir(target.parent)
    lock = target.with_name(target.name + ".lock")
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            break
        except FileExistsError:
            if _lock_is_stale(lock):
                lock.unlink(missing_ok=True)
                continue
            while lock.exists() and not target.is_file() and not _lock_is_stale(lock):
                time.sleep(5)
            if target.is_file():
                return inject.load_or_build(spec, progress=False, need_greenscreen=need_greenscreen)
    try:
        return inject.load_or_build(spec, progress=progress, need_greenscreen=need_greenscreen,
                                    workers=workers)
    finally:
        lock.unlink(missing_ok=True)


def _prefetch_bank(spec: inject.BankSpec, need_greenscreen: bool) -> None:
    """Child-process body: render a bank into the cache at low priority, on every core but the
    two the trainers use (one worker on this 2-core machine; many where a GPU trains)."""
    import signal

    os.nice(10)
    torch.set_num_threads(1)
    # BankPrefetch.stop() terminates this process: exit through the finally that frees the lock.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    shared_bank(spec, need_greenscreen, workers=max(1, (os.cpu_count() or 1) - 2))


class BankPrefetch:
    """Renders the next bank in a background process (spawned, so no torch state is forked)."""

    def __init__(self) -> None:
        self.proc = None
        self.spec: inject.BankSpec | None = None

    def start(self, spec: inject.BankSpec, need_greenscreen: bool) -> None:
        if not need_greenscreen or inject.bank_path(spec).is_file() or self.spec == spec:
            return  # procedural-only banks are not cached: nothing to prefetch
        import multiprocessing as mp

        self.stop()
        self.spec = spec
        self.proc = mp.get_context("spawn").Process(target=_prefetch_bank, args=(spec, need_greenscreen),
                                                    daemon=True)
        self.proc.start()

    def wait(self, spec: inject.BankSpec) -> None:
        if self.proc is not None and self.spec == spec:
            self.proc.join()
            self.proc, self.spec = None, None

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.terminate()
            self.proc.join()
        self.proc, self.spec = None, None


def _to_tensor(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(frames).to(device=device, dtype=torch.float32).div_(255.0)


def _val_indices(bank: inject.Bank, fold: int, seed: int, n: int = 128) -> np.ndarray:
    has_target = bank.masks[:, 0].reshape(len(bank), -1).any(1)
    pool = np.nonzero(has_target & (bank.block == fold))[0] if fold >= 0 else np.array([], int)
    if len(pool) < 16:
        pool = np.nonzero(has_target)[0]
    if len(pool) == 0:
        pool = np.arange(len(bank))
    rng = np.random.default_rng([seed, 777])
    return np.sort(rng.choice(pool, size=min(n, len(pool)), replace=False))


@torch.no_grad()
def check_alive(model: torch.nn.Module, frames: np.ndarray, masks: np.ndarray,
                device: torch.device, after_ramp: bool, max_saturated: float = 1.0) -> dict:
    """Output statistics on the validation batch; raises DeadOutput when dead."""
    was = model.training
    model.eval()
    x = _to_tensor(frames.reshape(-1, 1, *frames.shape[-2:]), device)
    h = model(x)
    model.train(was)
    p = losses.clip_heatmap(h).cpu().numpy().reshape(-1)
    m = masks.reshape(-1)
    stats = {
        "max": float(p.max()),
        "nonzero_frac": float((p > 0).mean()),
        "recall_05": float((p[m] >= 0.5).mean()) if m.any() else float("nan"),
        "fp_frac_05": float((p[~m] >= 0.5).mean()),
        "bg_saturated": float((p[~m] >= 1.0).mean()),
    }
    if stats["max"] <= 0.0:
        raise DeadOutput(f"dead output: heatmap is all zero on the validation batch ({stats})")
    if after_ramp and m.any() and stats["recall_05"] < DEAD_RECALL:
        raise DeadOutput(f"dead output: target recall at 0.5 is {stats['recall_05']:.4f} "
                         f"after the w ramp ({stats})")
    if after_ramp and max_saturated < 1.0 and stats["bg_saturated"] >= max_saturated:
        raise DeadOutput(f"saturated output: {stats['bg_saturated']:.3f} of the background pixels "
                         f"have H >= 1 after the w ramp, where P = min(H, 1) has no gradient "
                         f"({stats})")
    return stats


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def keep_heap() -> bool:
    """Make glibc keep freed memory for reuse: no mmap for large blocks (each would be returned on
    free and page-faulted in again, zero-filled, on the next step) and no trimming of the heap top.
    Returns whether the allocator took both settings (False off glibc: nothing changes)."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def run(args: argparse.Namespace) -> int:
    world, rank, local = _dist_env()
    if args.heap == "keep" and not keep_heap():
        print("note: --heap keep: this C library has no mallopt; the allocator is left as it is",
              file=sys.stderr, flush=True)
    if args.device:
        device = torch.device(args.device)
    else:
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.set_num_threads(max(1, args.threads))
    distributed = world > 1
    if distributed:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=60))
    is_main = rank == 0
    out: Path = args.out
    if is_main:
        paths.ensure_dir(out)

    try:
        return _train(args, device, world, rank, is_main, out)
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


def _train(args: argparse.Namespace, device: torch.device, world: int, rank: int,
           is_main: bool, out: Path) -> int:
    distributed = world > 1
    need_gs = not args.procedural_only

    def load_bank(index: int) -> inject.Bank:
        spec_k = bank_spec(args, index)
        # Rank 0 builds (or loads) the cached bank first; the others then load the cache.
        if is_main:
            prefetch.wait(spec_k)
            # Training waits for this one: render it on every core.
            b = shared_bank(spec_k, need_gs, progress=not args.no_progress, workers=os.cpu_count() or 1)
        if distributed:
            dist.barrier()
        if not is_main:
            b = inject.load_or_build(spec_k, progress=False, need_greenscreen=need_gs)
        return b

    prefetch = BankPrefetch()
    bank = load_bank(0)
    first_bank = bank.describe()
    train_idx = bank.train_indices(args.fold)
    shard = train_idx[rank::world]
    if len(shard) < args.batch:
        raise SystemExit(f"shard of {len(shard)} pairs is smaller than --batch {args.batch}")
    # Validation pairs come from the first bank whatever bank trains, so the figures of a long
    # run stay comparable from checkpoint to checkpoint.
    val = _val_indices(bank, args.fold, args.seed)
    val_frames, val_masks = bank.frames[val], bank.masks[val]
    if args.warmup > 0 and args.engine != "fast":
        raise SystemExit("--warmup needs --engine fast (the warm-up loss reads the pre-ReLU output)")

    torch.manual_seed(args.seed)
    random.seed(args.seed)
    model = FollowerNet().to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    target_frac = float(bank.masks[train_idx].mean())
    w_start = (losses.balanced_w(target_frac) if str(args.w_start) == "balanced"
               else float(args.w_start))
    pairs_per_step = args.batch * args.accum * world
    passes_per_step = 2 * pairs_per_step
    total_steps = max(1, math.ceil(args.passes / passes_per_step))
    warmup_steps = math.ceil(args.warmup / passes_per_step) if args.warmup > 0 else 0

    def bank_index(at_step: int) -> int:
        return (at_step * passes_per_step) // args.bank_every if args.bank_every > 0 else 0

    step, epoch, pos = 0, 0, 0
    init_meta: dict = {}
    if args.init is not None:
        if not Path(args.init).is_file():
            raise SystemExit(f"--init {args.init}: no such file")
        init_model, init_meta = load_final(args.init)
        model.load_state_dict(init_model.state_dict())
    ckpt_path = out / "checkpoint.pt"
    if args.resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck["world"] != world:  # the shards, hence the data positions, depend on the world
            raise SystemExit(f"checkpoint was written with world size {ck['world']}, now {world}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, epoch, pos = ck["step"], ck["epoch"], ck["pos"][rank]
        torch.set_rng_state(ck["torch_rng"])
        random.setstate(ck["py_rng"])
        if is_main:
            print(f"resumed from {ckpt_path} at step {step}", flush=True)
    elif args.resume and is_main:
        print(f"--resume: no checkpoint at {ckpt_path}, starting fresh", flush=True)

    current_bank = bank_index(step)
    if args.resume and ckpt_path.is_file() and ck.get("bank", 0) != current_bank:
        epoch, pos = 0, 0  # saved on the last step of the previous bank: the new one starts fresh
    if current_bank != 0:
        bank = load_bank(current_bank)
        shard = bank.train_indices(args.fold)[rank::world]
    if is_main and args.bank_every > 0:
        prefetch.start(bank_spec(args, current_bank + 1), need_gs)

    trained: torch.nn.Module = TrainView(model) if args.engine == "fast" else model
    net: torch.nn.Module = trained
    if distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            trained, device_ids=[device.index] if device.type == "cuda" else None)

    def order(ep: int) -> np.ndarray:
        # Bank 0 keeps the order of runs made before banks rotated.
        key = [args.seed, ep, rank] if current_bank == 0 else [args.seed, ep, rank, current_bank]
        return shard[np.random.default_rng(key).permutation(len(shard))]

    perm = order(epoch)

    def next_batch() -> np.ndarray:
        nonlocal epoch, pos, perm
        if pos + args.batch > len(perm):
            epoch, pos = epoch + 1, 0
            perm = order(epoch)
        idx = np.sort(perm[pos:pos + args.batch])
        pos += args.batch
        return idx

    def switch_bank(index: int) -> None:
        nonlocal bank, shard, current_bank, epoch, pos, perm
        bank = load_bank(index)
        shard = bank.train_indices(args.fold)[rank::world]
        current_bank, epoch, pos = index, 0, 0
        perm = order(0)
        if is_main:
            prefetch.start(bank_spec(args, index + 1), need_gs)

    meta = {
        "ws": args.ws, "w": args.w, "w_start": w_start, "target_pixel_frac": target_frac,
        "seed": args.seed, "fold": args.fold, "lr": args.lr, "lr_final": args.lr_final,
        "lr_drop_at": args.lr_drop_at, "lr_drop": args.lr_drop,
        "batch": args.batch, "accum": args.accum, "world": world, "ramp_steps": args.ramp,
        "passes_target": args.passes, "bank": first_bank, "train_pairs": int(len(train_idx)),
        "engine": args.engine, "warmup_passes": warmup_steps * passes_per_step,
        "bank_every": args.bank_every,
        "portrait_frac": args.portrait_frac, "portraits_from_bank": args.portraits_from_bank,
        "bank_set": dict(args.bank_set), "bank_set_from_bank": args.bank_set_from_bank,
        "bank_change": [[k, f, v] for k, (f, v) in args.bank_change],
        "device": str(device), "torch": torch.__version__,
        "input_size": [int(bank.frames.shape[-1]), int(bank.frames.shape[-2])],
    }
    if args.init is not None:
        # A fine-tune's budget is the sum of both runs: the model card reports it that way.
        meta["init"] = {"path": str(args.init),
                        "passes": passes_in_all(init_meta),
                        "ws": init_meta.get("ws"), "w": init_meta.get("w")}

    def gather_pos() -> list[int]:
        if not distributed:
            return [pos]
        t = torch.tensor([pos], dtype=torch.int64, device=device)
        allp = [torch.zeros_like(t) for _ in range(world)]
        dist.all_gather(allp, t)
        return [int(x.item()) for x in allp]

    def save_checkpoint() -> None:
        positions = gather_pos()
        if not is_main:
            return
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "epoch": epoch, "pos": positions, "world": world, "bank": current_bank,
                    "torch_rng": torch.get_rng_state(), "py_rng": random.getstate(),
                    "meta": meta}, tmp)
        tmp.replace(ckpt_path)

    log_f = open(out / "log.jsonl", "a") if is_main else None
    bar = None
    if is_main and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=total_steps * passes_per_step, initial=step * passes_per_step,
                   unit="img", unit_scale=True, desc=out.name, mininterval=1.0)
    t_last_ckpt = time.time()
    t_rate, passes_rate = time.time(), 0
    images_per_s = 0.0
    lh_v = ls_v = float("nan")
    stats: dict = {}
    # The dead-output checks wait for the end of the w ramp and of the warm-up loss.
    settle = warmup_steps + args.ramp
    checked_ramp = step >= settle
    strikes = 0
    net.train()
    # A stop request (scripts/campaign stop, a session ending) finishes the step in hand,
    # writes the checkpoint and exits, so a long run loses nothing it has done.
    import signal

    import threading

    stop_requested: list[int] = []
    previous_handlers = {}
    if not distributed and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous_handlers[sig] = signal.signal(sig, lambda signum, _frame: stop_requested.append(signum))
    try:
        while step < total_steps:
            if stop_requested:
                save_checkpoint()
                if is_main:
                    log_f.write(json.dumps({"step": step, "passes": step * passes_per_step,
                                            "stopped": f"signal {stop_requested[0]}"}) + "\n")
                    print(f"stopped by signal {stop_requested[0]} at step {step}: checkpoint written, "
                          "resume with --resume", flush=True)
                return EXIT_STOPPED
            if bank_index(step) != current_bank:
                switch_bank(bank_index(step))
            warming = step < warmup_steps
            # The warm-up's logistic loss weighs the background with the final w; the w ramp of
            # eq. 3 starts when the warm-up ends (jumping straight to w = 0.5 there killed the
            # last ReLU within ~130 steps, in both campaign runs).
            w = args.w if warming else losses.ramped_w(step - warmup_steps, args.ramp, args.w, w_start)
            lr_now = scheduled_lr(step, total_steps, passes_per_step, args.lr, args.lr_final,
                                  args.lr_drop_at, args.lr_drop)
            for g in opt.param_groups:
                g["lr"] = lr_now
            opt.zero_grad(set_to_none=True)
            lh_acc = ls_acc = 0.0
            for a in range(args.accum):
                idx = next_batch()
                fr = _to_tensor(bank.frames[idx], device)  # [B, 2, H, W]
                mk = torch.from_numpy(bank.masks[idx]).to(device)
                x = fr.reshape(-1, 1, fr.shape[-2], fr.shape[-1])
                sync = contextlib.nullcontext()
                if distributed and a < args.accum - 1:
                    sync = net.no_sync()
                with sync:
                    if warming:
                        z = net(x, pre_relu=True).reshape(fr.shape)
                        loss, lh, ls = losses.warmup_total_loss(z[:, 0], z[:, 1], mk[:, 0], mk[:, 1], w,
                                                                args.ws)
                    else:
                        h = net(x).reshape(fr.shape)
                        loss, lh, ls = losses.total_loss(h[:, 0], h[:, 1], mk[:, 0], mk[:, 1], w, args.ws)
                    (loss / args.accum).backward()
                lh_acc += float(lh.detach()) / args.accum
                ls_acc += float(ls.detach()) / args.accum
            opt.step()
            step += 1
            lh_v, ls_v = lh_acc, ls_acc
            passes_rate += passes_per_step
            if bar is not None:
                bar.update(passes_per_step)
            now = time.time()
            if now - t_rate >= 2.0:
                images_per_s = passes_rate / (now - t_rate)
                t_rate, passes_rate = now, 0
                if bar is not None:
                    bar.set_postfix(img_s=f"{images_per_s:.0f}", L_H=f"{lh_v:.4f}", L_S=f"{ls_v:.4f}",
                                    w=f"{w:.4f}")
            if is_main and (step % args.log_every == 0 or step == total_steps):
                if images_per_s == 0.0 and now > t_rate:  # first window not complete yet
                    images_per_s = passes_rate / (now - t_rate)
                log_f.write(json.dumps({"step": step, "passes": step * passes_per_step, "L_H": lh_v,
                                        "L_S": ls_v, "w": w, "lr": lr_now, "images_per_s": images_per_s,
                                        "loss": "warmup_logistic" if warming else "eq3",
                                        "bank": current_bank, "time": now}) + "\n")
                log_f.flush()
            if not checked_ramp and step >= settle:
                checked_ramp = True
                stats = check_alive(model, val_frames, val_masks, device, True)
            want_ckpt = now - t_last_ckpt >= args.checkpoint_every
            if distributed:  # every rank must take part in the position gather
                flag = torch.tensor([int(want_ckpt)], device=device)
                dist.broadcast(flag, 0)
                want_ckpt = bool(flag.item())
            if want_ckpt:
                stats = check_alive(model, val_frames, val_masks, device, step >= settle)
                # Saturation fluctuates while the model learns: only a persistent one is fatal.
                saturated = step >= settle and stats["bg_saturated"] >= args.max_saturated
                strikes = strikes + 1 if saturated else 0
                if strikes >= SATURATED_STRIKES:
                    check_alive(model, val_frames, val_masks, device, True, args.max_saturated)
                if is_main:  # validation statistics let a person watch a long run
                    log_f.write(json.dumps({"step": step, "passes": step * passes_per_step,
                                            "val": stats}) + "\n")
                    log_f.flush()
                save_checkpoint()
                t_last_ckpt = now
        save_checkpoint()
        stats = check_alive(model, val_frames, val_masks, device, step >= settle, args.max_saturated)
    except DeadOutput as e:
        if is_main:
            print(f"\nERROR: {e}\nNo final model was written. Lower --lr, lengthen --ramp or "
                  "change --seed.", file=sys.stderr, flush=True)
            if log_f:
                log_f.write(json.dumps({"step": step, "dead": str(e)}) + "\n")
        return EXIT_DEAD
    finally:
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
        prefetch.stop()
        if bar is not None:
            bar.close()
        if log_f:
            log_f.close()

    if is_main and stats.get("fp_frac_05", 0.0) > 0.5:
        print(f"WARNING: more than half of the background pixels are at P >= 0.5 on the "
              f"validation batch ({stats}); the model is not yet separating target from "
              "background (train longer).", file=sys.stderr, flush=True)
    if is_main:
        meta.update({"passes": step * passes_per_step, "steps": step, "val": stats,
                     "total_passes": step * passes_per_step + int(meta.get("init", {}).get("passes", 0)),
                     "final_L_H": lh_v, "final_L_S": ls_v})
        final = out / "final.pt"
        tmp = final.with_suffix(".tmp")
        torch.save({"state_dict": model.state_dict(), "meta": meta}, tmp)
        tmp.replace(final)
        (out / "final.json").write_text(json.dumps(meta, indent=2) + "\n")
        print(f"wrote {final} ({step * passes_per_step} image passes, val {stats})", flush=True)
    return 0


def scheduled_lr(step: int, total_steps: int, passes_per_step: int, lr: float, lr_final: float | None,
                 drop_at_passes: int | None, drop: float) -> float:
    """Learning rate at ``step``: constant ``lr`` or its cosine decay to ``lr_final``, times
    ``drop`` once ``drop_at_passes`` image passes are done (a function of the step alone, so a
    resumed run follows the same schedule as an unbroken one)."""
    base = lr if lr_final is None else cosine_lr(step, total_steps, lr, lr_final)
    if drop_at_passes is not None and step * passes_per_step >= drop_at_passes:
        return base * drop
    return base


def cosine_lr(step: int, total_steps: int, lr: float, lr_final: float) -> float:
    """Learning rate at ``step`` of a cosine decay from ``lr`` (step 0) to ``lr_final`` (the end)."""
    a = min(1.0, step / max(1, total_steps))
    return lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * a))


def passes_in_all(meta: dict) -> int:
    """The image passes behind a model, from the metadata ``load_final`` returned."""
    return int(meta.get("total_passes", meta.get("passes", 0)))


def load_final(path: Path | str) -> tuple[FollowerNet, dict]:
    """A trained model and its metadata from a final.pt (or a checkpoint.pt: its metadata gets the
    steps and passes done so far, and with its --init's, ``total_passes``; a run stopped mid-way
    has not done its target), or the weights of an exported model (.onnx: its initializers carry
    the state dict's names; metadata only the passes its model card states), so that a shipped
    model can be fine-tuned."""
    if str(path).endswith(".onnx"):
        import onnx
        from onnx import numpy_helper

        graph = onnx.load(str(path)).graph
        model = FollowerNet()
        want = model.state_dict()
        got = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in graph.initializer}
        if set(got) != set(want) or any(got[k].shape != want[k].shape for k in want):
            raise SystemExit(f"{path}: its weights are not the Table I network's "
                             f"(initializers {sorted(got)})")
        model.load_state_dict(got)
        model.eval()
        # The passes behind it, from its model card ("N passes in all"), so that a fine-tune's
        # card counts them; none when there is no card.
        card = Path(path).with_suffix(".md")
        m = re.search(r"(\d+) passes in all", card.read_text()) if card.is_file() else None
        return model, ({"total_passes": int(m.group(1))} if m else {})
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = FollowerNet()
    model.load_state_dict(ck["state_dict"] if "state_dict" in ck else ck["model"])
    model.eval()
    meta = dict(ck.get("meta", {}))
    if "step" in ck and "passes" not in meta:
        meta["steps"] = int(ck["step"])
        meta["passes"] = meta["steps"] * 2 * int(meta.get("batch", 1)) * int(meta.get("accum", 1)) * int(meta.get("world", 1))
        meta["total_passes"] = meta["passes"] + int((meta.get("init") or {}).get("passes", 0))
    return model, meta


