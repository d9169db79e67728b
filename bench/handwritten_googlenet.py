"""PoseNet-Euler GoogLeNet written by hand in plain PyTorch, the yardstick for our prototxt-built Net.

The architecture is caffe_models/posenet_euler/train_val.prototxt's: bvlc_googlenet's trunk (LRN after
pool1 and conv2, Caffe's ceil-mode pooling), PoseNet's three regression heads (xyz + Euler angles),
per head EuclideanLoss(xyz) + EuclideanLoss(euler) = sum ||d||^2 / (2N), weights 0.3, 0.3, 1.
It is written the way one would write it without Caffe in mind: nn.Conv2d, in-place ReLU,
nn.LocalResponseNorm, nn.Dropout, torch.cat.  ``copy_from_net`` copies the weights of a ``Net``
layer by layer (Caffe names), so both compute the same function.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# (name, 1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool proj): bvlc_googlenet's widths.
INCEPTIONS = [
    ("3a", 64, 96, 128, 16, 32, 32),
    ("3b", 128, 128, 192, 32, 96, 64),
    ("4a", 192, 96, 208, 16, 48, 64),
    ("4b", 160, 112, 224, 24, 64, 64),
    ("4c", 128, 128, 256, 24, 64, 64),
    ("4d", 112, 144, 288, 32, 64, 64),
    ("4e", 256, 160, 320, 32, 128, 128),
    ("5a", 256, 160, 320, 32, 128, 128),
    ("5b", 384, 192, 384, 48, 128, 128),
]
LOSS_WEIGHTS = {"1": 0.3, "2": 0.3, "3": 1.0}


class ConvReLU(nn.Module):
    def __init__(self, cin, cout, k, stride=1, pad=0):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, pad)

    def forward(self, x):
        return F.relu(self.conv(x), inplace=True)


class Inception(nn.Module):
    def __init__(self, cin, c1, c3r, c3, c5r, c5, cp):
        super().__init__()
        self.b1 = ConvReLU(cin, c1, 1)
        self.b3r = ConvReLU(cin, c3r, 1)
        self.b3 = ConvReLU(c3r, c3, 3, pad=1)
        self.b5r = ConvReLU(cin, c5r, 1)
        self.b5 = ConvReLU(c5r, c5, 5, pad=2)
        self.pp = ConvReLU(cin, cp, 1)
        self.out_channels = c1 + c3 + c5 + cp

    def forward(self, x):
        return torch.cat([self.b1(x), self.b3(self.b3r(x)), self.b5(self.b5r(x)),
                          self.pp(F.max_pool2d(x, 3, 1, 1, ceil_mode=True))], 1)

    def caffe_names(self, prefix):
        return {f"{prefix}/1x1": self.b1.conv, f"{prefix}/3x3_reduce": self.b3r.conv,
                f"{prefix}/3x3": self.b3.conv, f"{prefix}/5x5_reduce": self.b5r.conv,
                f"{prefix}/5x5": self.b5.conv, f"{prefix}/pool_proj": self.pp.conv}


class PoseHead(nn.Module):
    """Auxiliary heads 1 and 2: AVE pool 5/3, 1x1 conv 128, fc 1024, dropout 0.7, fc 3 + fc 3."""

    def __init__(self, cin, fc=1024, drop=0.7, reduce=True, spatial=4):
        super().__init__()
        self.reduce = ConvReLU(cin, 128, 1) if reduce else None
        width = 128 * spatial * spatial if reduce else cin
        self.fc1 = nn.Linear(width, fc)
        self.drop = nn.Dropout(drop)
        self.xyz = nn.Linear(fc, 3)
        self.rot = nn.Linear(fc, 3)

    def forward(self, x):
        if self.reduce is not None:
            x = self.reduce(x)
        x = self.drop(F.relu(self.fc1(x.flatten(1)), inplace=True))
        return self.xyz(x), self.rot(x)


def euclidean(a, b):
    d = a - b
    return (d * d).sum() / (2.0 * a.shape[0])


class ProjectLRN(nn.Module):
    """The project's LRN kernel (posenet_euler.layers.normalization_lrn), for a like-for-like
    comparison of graph overhead: with it both models run the same kernels."""

    def forward(self, x):
        from posenet_euler.layers.normalization_lrn import lrn_across_channels
        return lrn_across_channels(x, 5, 1e-4, 0.75, 1.0)


class PoseNetEulerGoogLeNet(nn.Module):
    """``lrn="torch"``: nn.LocalResponseNorm (what one writes by hand); ``"project"``: ours."""

    def __init__(self, lrn: str = "torch"):
        super().__init__()
        self.conv1 = ConvReLU(3, 64, 7, 2, 3)
        self.norm = (nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0) if lrn == "torch"
                     else ProjectLRN())
        self.conv2r = ConvReLU(64, 64, 1)
        self.conv2 = ConvReLU(64, 192, 3, pad=1)
        cin = 192
        self.inc = nn.ModuleDict()
        for name, *widths in INCEPTIONS:
            self.inc[name] = Inception(cin, *widths)
            cin = self.inc[name].out_channels
        self.head1 = PoseHead(512)
        self.head2 = PoseHead(528)
        self.head3 = PoseHead(1024, fc=2048, drop=0.5, reduce=False)

    def heads(self, data):
        """The three heads' (xyz, rot) predictions: what deploy.prototxt outputs
        (cls{1,2,3}_fc_xyz, cls{1,2,3}_fc_rot)."""
        mp = lambda x: F.max_pool2d(x, 3, 2, ceil_mode=True)  # noqa: E731
        x = self.norm(mp(self.conv1(data)))
        x = mp(self.norm(self.conv2(self.conv2r(x))))
        x = self.inc["3b"](self.inc["3a"](x))
        x = self.inc["4a"](mp(x))
        out1 = self.head1(F.avg_pool2d(x, 5, 3, ceil_mode=True))
        x = self.inc["4d"](self.inc["4c"](self.inc["4b"](x)))
        out2 = self.head2(F.avg_pool2d(x, 5, 3, ceil_mode=True))
        x = self.inc["5b"](self.inc["5a"](mp(self.inc["4e"](x))))
        out3 = self.head3(F.avg_pool2d(x, 7, 1, ceil_mode=True))
        return out1, out2, out3

    def forward(self, data, label):
        """Returns ({loss name: value}, total weighted loss), as the prototxt's six loss tops."""
        out1, out2, out3 = self.heads(data)
        lxyz, lrot = label[:, :3], label[:, 3:]
        losses = {}
        for k, (pxyz, prot) in zip("123", (out1, out2, out3)):
            losses[f"loss{k}_xyz"] = euclidean(pxyz, lxyz)
            losses[f"loss{k}_rot"] = euclidean(prot, lrot)
        total = sum(LOSS_WEIGHTS[n[4]] * v for n, v in losses.items())
        return losses, total

    def caffe_names(self) -> dict[str, nn.Module]:
        """Caffe layer name -> the nn.Conv2d / nn.Linear holding its weights."""
        names = {"conv1/7x7_s2": self.conv1.conv, "conv2/3x3_reduce": self.conv2r.conv,
                 "conv2/3x3": self.conv2.conv}
        for name, *_ in INCEPTIONS:
            names.update(self.inc[name].caffe_names(f"inception_{name}"))
        for k, h in (("1", self.head1), ("2", self.head2), ("3", self.head3)):
            if h.reduce is not None:
                names[f"cls{k}_reduction_pose"] = h.reduce.conv
            names[f"cls{k}_fc1_pose"] = h.fc1
            names[f"cls{k}_fc_pose_xyz"] = h.xyz
            names[f"cls{k}_fc_pose_rot"] = h.rot
        return names

    @torch.no_grad()
    def copy_from_net(self, net) -> None:
        """Copy every weight and bias from our prototxt-built ``Net`` (shapes must agree exactly)."""
        layers = net.layer_dict
        mods = self.caffe_names()
        missing = [n for n, l in layers.items() if len(l.blobs) and n not in mods]
        if missing:
            raise ValueError(f"hand-written model has no layer for {missing}")
        for name, mod in mods.items():
            w, b = layers[name].blobs[0], layers[name].blobs[1]
            if tuple(w.shape) != tuple(mod.weight.shape) or tuple(b.shape) != tuple(mod.bias.shape):
                raise ValueError(f"layer '{name}': net has {tuple(w.shape)}/{tuple(b.shape)}, "
                                 f"hand-written {tuple(mod.weight.shape)}/{tuple(mod.bias.shape)}")
            mod.weight.copy_(w)
            mod.bias.copy_(b)

    def param_groups(self, net, base_lr: float, weight_decay: float) -> list[dict]:
        """torch.optim groups with each parameter's lr_mult / decay_mult taken from the Net."""
        layers = net.layer_dict
        groups: dict[tuple, list] = {}
        for name, mod in self.caffe_names().items():
            for p, q in zip((mod.weight, mod.bias), layers[name].blobs):
                groups.setdefault((q.lr_mult, q.decay_mult), []).append(p)
        return [{"params": ps, "lr": base_lr * lr, "weight_decay": weight_decay * dm}
                for (lr, dm), ps in groups.items()]
