"""The X-Section trainer: network, shard datasets, preprocessing, training, 2-D evaluation, prediction.

Public API (imported lazily, so ``import xsection_toolkit.trainer.cli`` does not pull in torch):

- :class:`XSectionNet` (``model``); ``preprocess.preprocess`` (a submodule of the same name)
- :class:`ShardDataset`, :func:`concat` (``data``)
- :class:`TrainConfig` and ``train.train`` (a submodule of the same name); :func:`evaluate_checkpoint` (``evaluate``)
- :func:`thickness_metrics`, :class:`ThicknessMetrics`, :func:`masked_l2` (``metrics``)
- :func:`predict_frame`, :func:`paste_back` (the crop inverse of ``dataset_spec.crop``), :func:`predict_crops` (``predict``); :func:`load_model` (``checkpoint``)
"""

from importlib import import_module

_WHERE = {
    "XSectionNet": "model", "ShardDataset": "data", "concat": "data", "TrainConfig": "train",
    "evaluate_checkpoint": "evaluate", "thickness_metrics": "metrics", "ThicknessMetrics": "metrics", "masked_l2": "metrics", "predict_frame": "predict", "paste_back": "predict",
    "predict_crops": "predict", "load_model": "checkpoint",
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(import_module(f"xsection_toolkit.trainer.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
