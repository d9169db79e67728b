"""The paper's GoogLeNet nets in the proxy study (``--model paper``): their cost, counted.

:func:`forward_macs` counts the multiply-accumulates of one forward pass of a net from its layers'
shapes (Convolution and InnerProduct: top elements x the weights each reads; every other layer is
ignored, a few per cent of GoogLeNet's). :func:`gpu_estimate` turns that into a training time
under stated assumptions: a training iteration costs 3 forward passes (forward, and backward to
activations and to weights, each about one forward) and the GPU sustains ``tflops`` of useful
FP32/TF32 work on these layers; nothing of it is a measurement on a GPU.
"""
from __future__ import annotations


def forward_macs(model) -> dict:
    """{"macs": per image, "by_type": {type: macs}} of the deploy or train_val net ``model``
    (a prototxt path; a train_val's Data layers become an Input of the crop)."""
    from ...net import Net
    from ..eval_net import prepare_net_param

    net_param, _ = prepare_net_param(str(model))
    net = Net(net_param, phase="TEST")
    total, by = 0, {}
    for layer in net.layer_list:
        if layer.TYPE not in ("Convolution", "InnerProduct") or not len(layer.blobs):
            continue
        w = layer.blobs[0]
        top = layer.top_shapes[0]
        if layer.TYPE == "Convolution":
            per = w.numel() * top[2] * top[3] if len(top) == 4 else w.numel()
        else:
            per = w.numel()
        total += per                      # per image: the weights times the output map
        by[layer.TYPE] = by.get(layer.TYPE, 0) + per
    return {"macs": int(total), "by_type": by}


def gpu_estimate(macs_per_image: float, *, batch: int = 64, iterations: int, cells: int,
                 tflops: float = 40.0, test_images: int = 0) -> dict:
    """Hours of GPU time for ``cells`` trainings of ``iterations`` at ``batch`` (3 forward passes
    an iteration) plus one forward over ``test_images`` each, at ``tflops`` sustained."""
    flop_iter = 3 * 2 * macs_per_image * batch
    s_iter = flop_iter / (tflops * 1e12)
    per_cell = iterations * s_iter + 2 * macs_per_image * test_images / (tflops * 1e12)
    return {"flop_per_iteration": flop_iter, "s_per_iteration": s_iter,
            "s_per_cell": per_cell, "hours": cells * per_cell / 3600, "assumed_tflops": tflops}
