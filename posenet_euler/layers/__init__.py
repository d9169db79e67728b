"""Caffe's layers, one family a module, each class registered under Caffe's ``type`` string.

Every family is imported here by name (as timm's ``models/__init__.py`` does), so importing any
layer module registers all of them, and a mistyped or broken family fails loudly at import.
:func:`~posenet_euler.layers.base.layer_class` looks a type up; its error lists the known types.
"""
from . import (  # noqa: F401  (imported for their @register side effect)
    common,
    data,
    dummy_data,
    extensions,
    extensions_pose,
    hdf5_data,
    image_data,
    input,
    loss,
    loss_contrastive,
    neuron,
    normalization,
    normalization_lrn,
    pooling,
    python_layer,
    vision,
)
from .base import BuildContext, Layer, known_types, layer_class, register

__all__ = ["BuildContext", "Layer", "known_types", "layer_class", "register"]
