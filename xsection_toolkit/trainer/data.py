"""Torch datasets over shard folders (see ``dataset_spec/shards.py``).

h5py handles must not cross a ``fork``: files are opened lazily on first read inside whichever process reads
(each DataLoader worker), cached per process id, and dropped when pickled. ``dataset[list_of_indices]`` (what
:func:`make_loader` asks for) and ``__getitems__`` (what a plain ``DataLoader(batch_size=...)`` asks for) read a
whole batch in one call and preprocess it vectorised; decoding the LZF chunks is then the dominant cost (see
``benchmarks/bench_trainer.py``).

A folder of WebDataset tars written by ``xsection export --to webdataset`` (``dataset_spec/webdataset.py``) reads
like an HDF5 dataset folder: the samples in the same order, the same arrays, the split from their ``split`` field.
Its tars are indexed once (member offsets from the tar headers) and read by seeking, so batches are random access
as with HDF5.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec import webdataset as wds
from xsection_toolkit.dataset_spec.crop import CROP_SIZE
from xsection_toolkit.trainer.preprocess import base_inputs, is_scaled, num_channels, pixel_size_m, preprocess

#: The silhouettes the network can be given (ShardDataset ``mask_input``).
MASK_INPUTS = ("visible", "amodal")

PathLike = str | os.PathLike


def _crop_margin(manifest: dict) -> float:
    """The crop margin in a manifest's generator config (synthetic: crop.margin; YCB-Video: crop_margin); 1.0."""
    config = manifest.get("config") or {}
    margin = (config.get("crop") or {}).get("margin", config.get("crop_margin", 1.0))
    return float(margin)


def _as_roots(root: PathLike | Sequence[PathLike]) -> list[Path]:
    return [Path(root)] if isinstance(root, (str, os.PathLike)) else [Path(r) for r in root]


class _Shard:
    """An open shard file with its dataset objects cached: looking a dataset up by name costs as much as
    decoding a small chunk, so it is done once per process, not per sample."""

    def __init__(self, h5):
        self.file = h5
        self._ds = {}

    def __getitem__(self, name: str):
        ds = self._ds.get(name)
        if ds is None:
            ds = self._ds[name] = self.file[name]
        return ds


def _unreadable_shard(root: Path, manifest: dict) -> str:
    """The message for the first shard of ``root`` that h5py cannot open, naming it."""
    import h5py

    for path in spec.shard_paths(root, manifest):
        try:
            with h5py.File(path, "r") as h5:
                h5["split"][()]
        except (OSError, KeyError) as exc:
            return (f"{path}: not a readable shard (truncated or corrupt: {exc}); `xsection validate {root}` lists "
                    f"every problem")
    return f"{root}: a shard could not be read; `xsection validate {root}` lists every problem"


class ShardDataset(Dataset):
    """Samples of one split of one or more dataset folders, as network-ready tensors.

    Parameters
    ----------
    root : dataset folder (with ``manifest.json``, or a WebDataset export with ``info.json``), or a list of them
        (concatenated in order, the two kinds mixed as they come)
    split : ``"train"``, ``"val"`` or None (all samples)
    inputs : ``"ds"``, ``"rgbd"`` or their ``"+scale"`` layouts (see :mod:`xsection_toolkit.trainer.preprocess`)
    inpaint : fill depth holes with Telea inpainting (the test-time setting; training's ``inpaint`` field)
    imagenet_norm : ImageNet-normalise RGB (``rgbd`` only)
    augment : an :class:`~xsection_toolkit.trainer.augment.AugmentConfig` to augment every read (training only;
        None = the stored crops as they are). Draws come from ``(augment_seed, epoch, indices)``: set ``epoch``
        before each epoch's loader is made, and a resumed run sees the same augmented batches.
    mask_input : ``"visible"`` (the ``mask`` field) or ``"amodal"`` (``amodal_mask``, the object's whole
        silhouette, as if no occluder were there): the silhouette the network sees, in its mask channel and as the
        object region of depth centring. The loss always uses the visible ``mask`` (thickness is defined there).
        ``"amodal"`` needs shards with ``amodal_mask`` (clutter datasets) and the ``ds`` inputs.
    object_labels : items also carry the crop's object as an index into :attr:`object_names` (the names of every
        folder's manifest, in first-seen order, so the same object in two folders is one class): the target of the
        network's object head (training only)

    Item ``i``: ``(x, thickness, mask)`` = (C, H, W) float32, (1, H, W) float32 metres, (1, H, W) uint8 0/1
    (uint8 keeps the worker-to-trainer transfer small; the loss casts it), and with ``object_labels`` a fourth,
    the object index: () int64, -1 where the folder's ``object_id`` names no object of its list.
    """

    def __init__(self, root: PathLike | Sequence[PathLike], split: str | None = "train", inputs: str = "ds",
                 inpaint: bool = False, imagenet_norm: bool = False, augment=None, augment_seed: int = 0,
                 mask_input: str = "visible", object_labels: bool = False):
        num_channels(inputs)
        if mask_input not in MASK_INPUTS:
            raise ValueError(f"mask_input must be one of {MASK_INPUTS}, got {mask_input!r}")
        if mask_input == "amodal" and base_inputs(inputs) != "ds":
            raise ValueError(f"mask_input 'amodal' needs inputs 'ds' (inputs {inputs!r} has no silhouette channel)")
        self.mask_input = mask_input
        self.augment, self.augment_seed, self.epoch = augment, augment_seed, 0
        self.roots = _as_roots(root)
        self.split, self.inputs, self.inpaint, self.imagenet_norm = split, inputs, inpaint, imagenet_norm
        self.paths: list[Path] = []
        self.object_labels = object_labels
        self.object_names: list[str] = []
        self._labels_of_shard: list[np.ndarray] = []  # per shard: its folder's object_id -> index in object_names
        shard_of, rows = [], []
        sizes, margins = set(), []
        # shard position in self.paths -> the index of a WebDataset tar (absent: an HDF5 shard)
        self._tars: dict[int, wds.TarIndex] = {}
        for r in self.roots:
            if wds.is_webdataset(r):
                self._add_tars(r, split, sizes, margins, shard_of, rows)
                continue
            manifest = spec.read_manifest(r)
            sizes.add((int(manifest["crop_width"]), int(manifest["crop_height"])))
            margins.append(_crop_margin(manifest))
            try:
                locations = spec.sample_locations(r, split)
            except OSError:  # h5py's message does not name the file: find the one that fails
                raise spec.SpecError(_unreadable_shard(r, manifest)) from None
            labels = self._object_labels(r, manifest)
            for path, row in locations:
                if not self.paths or self.paths[-1] != path:
                    self.paths.append(path)
                    self._labels_of_shard.append(labels)
                shard_of.append(len(self.paths) - 1)
                rows.append(row)
        if len(sizes) > 1:
            raise spec.SpecError(f"{[str(r) for r in self.roots]}: datasets have different crop sizes {sorted(sizes)}")
        self.crop_size = sizes.pop() if sizes else CROP_SIZE  # (width, height) px
        # Box growth factor the crops were made with (xsection_toolkit.dataset_spec.crop.crop_box_4x3); prediction must use the same.
        self.crop_margin = margins[0] if margins else 1.0
        if len(set(margins)) > 1:
            warnings.warn(f"{[str(r) for r in self.roots]}: crop margins differ {margins}; prediction will use "
                          f"{self.crop_margin}", stacklevel=2)
        if mask_input == "amodal":
            import h5py

            for k, path in enumerate(self.paths):
                if k in self._tars:
                    if "amodal_mask" not in self._tars[k].fields:
                        raise spec.SpecError(f"{path}: no field 'amodal_mask' (mask_input 'amodal' needs a dataset "
                                             f"rendered with clutter)")
                    continue
                with h5py.File(path, "r") as h5:
                    if "amodal_mask" not in h5:
                        raise spec.SpecError(f"{path}: no field 'amodal_mask' (mask_input 'amodal' needs a dataset "
                                             f"rendered with clutter)")
        self.shard_of = np.asarray(shard_of, dtype=np.int32)
        self.rows = np.asarray(rows, dtype=np.int64)
        self._handles: dict[int, object] = {}
        self._pid = None

    def _add_tars(self, root: Path, split: str | None, sizes: set, margins: list, shard_of: list, rows: list) -> None:
        """Index the tars of the WebDataset export ``root`` as the HDF5 branch of ``__init__`` lists shards."""
        info = wds.read_info(root)
        labels = self._object_labels(root, info)
        sizes.add((int(info["crop_width"]), int(info["crop_height"])))
        margins.append(_crop_margin(info))
        if split is not None and split not in spec.SPLITS:
            raise ValueError(f"split must be one of {spec.SPLITS} or None, got {split!r}")
        for index in wds.index_dataset(root, info):
            keep = np.arange(len(index)) if split is None else np.flatnonzero(index.split == spec.SPLIT_CODE[split])
            if keep.size == 0:
                continue
            self.paths.append(index.path)
            self._labels_of_shard.append(labels)
            self._tars[len(self.paths) - 1] = index
            shard_of.extend([len(self.paths) - 1] * keep.size)
            rows.extend(int(r) for r in keep)

    def _object_labels(self, root: Path, manifest: dict) -> np.ndarray:
        """``object_id`` -> index in :attr:`object_names` for the folder ``root`` (its manifest's or info's list)."""
        names = manifest.get("object_names")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            if self.object_labels:
                raise spec.SpecError(f"{root}: field 'object_names' is not a list of names (object labels need it)")
            return np.zeros(0, dtype=np.int64)
        for name in names:
            if name not in self.object_names:
                self.object_names.append(name)
        return np.array([self.object_names.index(n) for n in names], dtype=np.int64)

    # -- file handles -------------------------------------------------------------------------------
    def _h5(self, shard: int):
        """The open shard ``shard`` of this process: HDF5, or a tar that reads alike (``h5[name][rows]``)."""
        if self._pid != os.getpid():  # first use in this process (e.g. a fresh worker): never reuse a parent's handle
            self._handles, self._pid = {}, os.getpid()
        h5 = self._handles.get(shard)
        if h5 is None and shard in self._tars:
            h5 = self._handles[shard] = wds.TarShard(self._tars[shard])
        if h5 is None:
            import h5py

            h5 = self._handles[shard] = _Shard(h5py.File(self.paths[shard], "r"))
        return h5

    def close(self) -> None:
        """Close this process's open shard files."""
        if self._pid == os.getpid():
            for h5 in self._handles.values():
                h5.file.close()
        self._handles = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"], state["_pid"] = {}, None
        return state

    # -- reading ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.rows)

    def _fields(self) -> tuple[str, ...]:
        # The "+scale" layouts need each crop's box and intrinsics for its pixel size (image_size: to flip the box).
        scale = ("crop_box", "K", "image_size") if is_scaled(self.inputs) else ()
        labels = ("object_id",) if self.object_labels else ()
        if base_inputs(self.inputs) == "rgbd":
            return ("rgb", "depth", "mask", "thickness") + scale + labels
        return (("depth", "mask", "thickness") + (("amodal_mask",) if self.mask_input == "amodal" else ()) + scale
                + labels)

    def read_raw(self, indices: Sequence[int], fields: Sequence[str] | None = None, alloc=None
                 ) -> dict[str, np.ndarray]:
        """Stored arrays of the samples at ``indices``, stacked: e.g. ``depth`` (N, H, W) float32.

        ``alloc(name, shape, dtype) -> ndarray`` may supply the output arrays (e.g. in shared memory).
        """
        fields = tuple(fields or self._fields())
        idx = np.asarray(indices, dtype=np.int64)
        w, h = self.crop_size
        out = {}
        for name in fields:
            f = spec.FIELD_BY_NAME[name]
            shape = (len(idx), *spec.field_shape(f, w, h))
            out[name] = alloc(name, shape, f.dtype) if alloc else np.empty(shape, dtype=f.dtype)
        # Runs of consecutive rows of one shard are read as one slice per field: one HDF5 call per run instead of
        # one per sample (sequential evaluation reads whole batches this way; see EpochBatchSampler(block=...)).
        order = np.lexsort((self.rows[idx], self.shard_of[idx]))
        shards, rows = self.shard_of[idx][order], self.rows[idx][order]
        breaks = np.flatnonzero((np.diff(shards) != 0) | (np.diff(rows) != 1)) + 1
        for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(idx)]):
            h5 = self._h5(int(shards[a]))
            r0, pos = int(rows[a]), order[a:b]
            for name in fields:
                if b - a == 1:
                    out[name][pos[0]] = h5[name][r0]
                else:
                    out[name][pos] = h5[name][r0:r0 + (b - a)]
        return out

    def get_batch(self, indices: Sequence[int]) -> tuple[torch.Tensor, ...]:
        """Samples ``indices`` as batched tensors ``(x (N, C, H, W), thickness (N, 1, H, W), mask (N, 1, H, W))``
        (and ``labels (N,)`` with ``object_labels``), read and preprocessed in one vectorised pass."""
        # In a DataLoader worker the returned arrays are made in shared memory from the start: sending a batch to
        # the trainer then passes a handle instead of copying ~8-13 MB into a fresh shared segment.
        shared = torch.utils.data.get_worker_info() is not None
        tensors: dict[str, torch.Tensor] = {}

        def alloc(name, shape, dtype):
            if not shared or name not in ("x", "thickness", "mask"):
                return np.empty(shape, dtype)
            proto = torch.from_numpy(np.empty(0, dtype))
            # Allocated in shared memory directly, as torch's own default_collate does in workers
            # (share_memory_() on an existing tensor would copy it there).
            storage = proto._typed_storage()._new_shared(int(np.prod(shape)), device=proto.device)
            tensors[name] = proto.new(storage).view(shape)
            return tensors[name].numpy()

        raw = self.read_raw(indices, alloc=alloc)
        key = "amodal_mask" if self.mask_input == "amodal" else "mask"
        mask_in = raw[key]
        if self.augment is not None:
            from xsection_toolkit.trainer.augment import augment_batch

            rng = np.random.default_rng([self.augment_seed, self.epoch, *(int(i) for i in indices)])
            mask_in = augment_batch(raw, rng, self.augment, key)["mask_in"]
        # After augmentation: a jittered box changes the pixel size with the crop.
        px = (pixel_size_m(raw["depth"], mask_in, raw["crop_box"], raw["K"], self.crop_size)
              if is_scaled(self.inputs) else None)
        x = preprocess(raw["depth"], mask_in, raw.get("rgb"), inputs=self.inputs, inpaint=self.inpaint,
                       imagenet_norm=self.imagenet_norm, pixel_size=px,
                       out=alloc("x", (len(raw["depth"]), num_channels(self.inputs), *self.crop_size[::-1]), np.float32))
        t, m = (tensors[k] if k in tensors else torch.from_numpy(raw[k]) for k in ("thickness", "mask"))
        batch = (torch.from_numpy(x) if "x" not in tensors else tensors["x"], t[:, None], m[:, None])
        if self.object_labels:
            batch += (torch.from_numpy(self._labels(indices, raw["object_id"])),)
        return batch

    def _labels(self, indices: Sequence[int], object_id: np.ndarray) -> np.ndarray:
        """(N,) int64 indices into :attr:`object_names` of stored ``object_id`` (N,); -1 where it names none."""
        out = np.full(len(object_id), -1, dtype=np.int64)
        for k, (i, oid) in enumerate(zip(indices, object_id)):
            lut = self._labels_of_shard[self.shard_of[int(i)]]
            if 0 <= int(oid) < len(lut):
                out[k] = lut[int(oid)]
        return out

    def __getitems__(self, indices: Sequence[int]) -> list[tuple[torch.Tensor, ...]]:
        # Used by a plain DataLoader(batch_size=...): one batched read, split for its collate function.
        batch = self.get_batch(indices)
        return [tuple(v[k] for v in batch) for k in range(len(batch[0]))]

    def __getitem__(self, index):
        """One sample for an int; a whole batch (see :meth:`get_batch`) for a list of indices."""
        if isinstance(index, (int, np.integer)):
            return tuple(v[0] for v in self.get_batch([int(index)]))
        return self.get_batch(index)

    def mean_object_thickness(self) -> float:
        """Mean thickness over all object pixels (mask) of this dataset's samples: the paper's 2-D baseline."""
        total, count = 0.0, 0
        for shard in range(len(self.paths)):
            rows = self.rows[self.shard_of == shard]
            if rows.size == 0:
                continue
            h5 = self._h5(shard)
            # Whole-shard reads are one call each; select the split's rows after.
            t, m = h5["thickness"][()][rows], h5["mask"][()][rows].astype(bool)
            total += float(t[m].sum(dtype=np.float64))
            count += int(m.sum())
        return total / count if count else float("nan")


def concat(roots: Sequence[PathLike], split: str | None = "train", inputs: str = "ds", **kwargs) -> ShardDataset:
    """One dataset over several folders (e.g. synthetic + YCB-Video-aligned fine-tuning data)."""
    return ShardDataset(list(roots), split=split, inputs=inputs, **kwargs)


class EpochBatchSampler(Sampler):
    """Deterministic batches of dataset indices: epoch ``e`` is a permutation drawn from ``(seed, e)`` alone.

    Because the order depends on nothing else (not the global RNG, not how many epochs ran in this process), a
    resumed run sees exactly the batches an uninterrupted one would; ``start_batch`` skips the batches of an epoch
    already trained before the interruption. ``max_batches`` caps an epoch (quick runs).

    ``block`` > 1 shuffles blocks of that many consecutive samples instead of single samples (the block grid is
    shifted by a random offset each epoch, so blocks differ between epochs): consecutive rows of a shard are then
    read as one slice, which cuts per-sample HDF5 call overhead, at the cost of some within-batch correlation.
    """

    def __init__(self, n: int, batch_size: int, seed: int = 0, epoch: int = 0, shuffle: bool = True,
                 start_batch: int = 0, max_batches: int | None = None, block: int = 1):
        self.n, self.batch_size, self.seed, self.epoch = n, batch_size, seed, epoch
        self.shuffle, self.start_batch, self.max_batches, self.block = shuffle, start_batch, max_batches, max(block, 1)

    def num_batches(self) -> int:
        """Batches per epoch (the last may be short), capped by ``max_batches``."""
        full = -(-self.n // self.batch_size)
        return full if self.max_batches is None else min(full, self.max_batches)

    def __len__(self) -> int:
        return max(self.num_batches() - self.start_batch, 0)

    def order(self) -> np.ndarray:
        """(n,) int64: the epoch's sample order."""
        if not self.shuffle:
            return np.arange(self.n)
        rng = np.random.default_rng([self.seed, self.epoch])
        if self.block == 1:
            return rng.permutation(self.n)
        shift = int(rng.integers(self.block))
        edges = np.r_[0, np.arange(shift or self.block, self.n, self.block), self.n]
        blocks = [np.arange(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        return np.concatenate([blocks[i] for i in rng.permutation(len(blocks))])

    def __iter__(self) -> Iterator[list[int]]:
        order = self.order()
        for b in range(self.start_batch, self.num_batches()):
            yield order[b * self.batch_size:(b + 1) * self.batch_size].tolist()


def worker_init(worker_id: int) -> None:
    """Seed numpy and ``random`` in each worker from torch's per-worker seed (itself from the loader generator)."""
    import random

    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(dataset: ShardDataset, batch_sampler: Sampler | None = None, batch_size: int = 50,
                num_workers: int = 2, seed: int = 0, pin_memory: bool = False) -> torch.utils.data.DataLoader:
    """DataLoader with lazily opened h5py files per worker and seeded workers.

    Without ``batch_sampler``, batches are in order (evaluation).
    """
    if batch_sampler is None:
        batch_sampler = EpochBatchSampler(len(dataset), batch_size, shuffle=False)
    # The sampler yields whole index lists and batch_size=None hands each list to dataset[list]: the batch is read
    # and preprocessed as one array, with no per-sample split and re-stack by a collate function.
    return torch.utils.data.DataLoader(
        dataset, sampler=batch_sampler, batch_size=None, num_workers=num_workers, pin_memory=pin_memory,
        worker_init_fn=worker_init, generator=torch.Generator().manual_seed(seed),
        persistent_workers=False, prefetch_factor=4 if num_workers > 0 else None)
