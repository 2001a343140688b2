"""A PyTorch DINO training step written from the facts of facebookresearch/dino (main_dino.py, utils.py,
vision_transformer.py): the ground truth train/pretrain/dino_step.py must match.

    student = MultiCrop(VisionTransformer(...), DINOHead(...))   teacher = the same, loaded from the student
    loss = DINOLoss(out_dim, n_crops, ...)                       optimizer = AdamW(params_groups(student))
    dino_step(student, teacher, loss, optimizer, crops, epoch, lr, wd, momentum, clip_grad, freeze_last_layer)

The backbone is convert/torch_reference.py's ViT (DINO's names) with the CLS token as its output; the head has
DINO's names (mlp.0/2/4, last_layer.weight_g/weight_v through torch.nn.utils.weight_norm). Crops are NCHW,
normalised, a list: the 2 global crops first (each (B, 3, G, G)), then the local ones. No drop path: stochastic
depth draws random masks that two frameworks cannot share (vitjax/drop_path.py is tested on its own).

iBOT (bytedance/ibot main_ibot.py, models/vision_transformer.py, shared head), the ground truth of the patch loss:

    student, teacher = tiny_ibot_models(...)      the student's backbone has `masked_embed` (1, dim); the teacher not
    loss = IBOTLoss(out_dim, n_crops, ...)        DINO's CLS term + lambda2 * the masked patch term, two centres
    ibot_step(student, teacher, loss, optimizer, crops, masks, epoch, lr, wd, momentum, ...)

masks: one (B, gh, gw) bool tensor per global crop.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from convert.torch_reference import VisionTransformer


class DINOHead(nn.Module):
    def __init__(self, in_dim, out_dim, hidden_dim=2048, bottleneck_dim=256, norm_last_layer=True):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim),
                                 nn.GELU(), nn.Linear(hidden_dim, bottleneck_dim))
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02, a=-2.0, b=2.0)
                nn.init.zeros_(m.bias)
        with warnings.catch_warnings():  # weight_norm is deprecated for parametrizations, whose names differ
            warnings.simplefilter("ignore")
            self.last_layer = nn.utils.weight_norm(nn.Linear(bottleneck_dim, out_dim, bias=False))
        self.last_layer.weight_g.data.fill_(1)
        if norm_last_layer:
            self.last_layer.weight_g.requires_grad = False

    def forward(self, x):
        x = F.normalize(self.mlp(x), dim=-1, p=2)
        return self.last_layer(x)


class MultiCrop(nn.Module):
    """utils.MultiCropWrapper: the backbone once per run of same-resolution crops, the head on all outputs."""

    def __init__(self, backbone: VisionTransformer, head: DINOHead):
        super().__init__()
        self.backbone, self.head = backbone, head

    def forward(self, crops):
        feats, start = [], 0
        sizes = [c.shape[-1] for c in crops]
        while start < len(crops):
            end = start
            while end < len(crops) and sizes[end] == sizes[start]:
                end += 1
            tokens, _ = self.backbone(torch.cat(crops[start:end]))
            feats.append(tokens[:, 0])  # the CLS token
            start = end
        return self.head(torch.cat(feats))


class DINOLoss(nn.Module):
    def __init__(self, out_dim, n_crops, teacher_temp_schedule, student_temp=0.1, center_momentum=0.9):
        super().__init__()
        self.student_temp, self.center_momentum, self.n_crops = student_temp, center_momentum, n_crops
        self.register_buffer("center", torch.zeros(1, out_dim))
        self.teacher_temp_schedule = np.asarray(teacher_temp_schedule)  # per epoch

    def forward(self, student_output, teacher_output, epoch):
        student_out = (student_output / self.student_temp).chunk(self.n_crops)
        temp = self.teacher_temp_schedule[epoch]
        teacher_out = F.softmax((teacher_output - self.center) / temp, dim=-1).detach().chunk(2)
        total, terms = 0, 0
        for iq, q in enumerate(teacher_out):
            for v in range(len(student_out)):
                if v == iq:  # never a view against itself
                    continue
                total += torch.sum(-q * F.log_softmax(student_out[v], dim=-1), dim=-1).mean()
                terms += 1
        total /= terms
        self.update_center(teacher_output)
        return total

    @torch.no_grad()
    def update_center(self, teacher_output):
        batch_center = torch.sum(teacher_output, dim=0, keepdim=True) / len(teacher_output)
        self.center = self.center * self.center_momentum + batch_center * (1 - self.center_momentum)


def params_groups(model):
    """utils.get_params_groups: no weight decay on biases and 1-D tensors; frozen tensors left out."""
    regularized, not_regularized = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (not_regularized if name.endswith(".bias") or p.ndim == 1 else regularized).append(p)
    return [{"params": regularized}, {"params": not_regularized, "weight_decay": 0.0}]


def clip_gradients(model, clip):
    for p in model.parameters():
        if p.grad is not None:
            coef = clip / (p.grad.data.norm(2) + 1e-6)
            if coef < 1:
                p.grad.data.mul_(coef)


def cancel_gradients_last_layer(epoch, model, freeze_last_layer):
    if epoch >= freeze_last_layer:
        return
    for name, p in model.named_parameters():
        if "last_layer" in name:
            p.grad = None


def set_schedule(optimizer, lr, wd):
    """The iteration's lr on every group, its weight decay on the first (the only regularized one)."""
    for i, group in enumerate(optimizer.param_groups):
        group["lr"] = lr
        if i == 0:
            group["weight_decay"] = wd


def student_update(student, optimizer, loss, epoch, clip_grad, freeze_last_layer, grads: dict | None):
    """Backward, per-tensor clipping, the last layer's gradients dropped while frozen, the AdamW step; `grads`
    gets a copy of every clipped gradient."""
    optimizer.zero_grad()
    loss.backward()
    if clip_grad:
        clip_gradients(student, clip_grad)
    if grads is not None:
        grads.update({n: p.grad.detach().numpy().copy() for n, p in student.named_parameters() if p.grad is not None})
    cancel_gradients_last_layer(epoch, student, freeze_last_layer)
    optimizer.step()


def dino_step(student, teacher, loss_fn, optimizer, crops, epoch, lr, wd, momentum, clip_grad=3.0,
              freeze_last_layer=1, grads: dict | None = None) -> float:
    """One iteration of train_one_epoch (fp32, one process); returns the loss. `grads`: filled with a copy of
    every clipped gradient {name: array} (what the parity test conditions on)."""
    set_schedule(optimizer, lr, wd)
    teacher_output = teacher(crops[:2])
    student_output = student(crops)
    loss = loss_fn(student_output, teacher_output, epoch)
    student_update(student, optimizer, loss, epoch, clip_grad, freeze_last_layer, grads)
    with torch.no_grad():
        for param_q, param_k in zip(student.parameters(), teacher.parameters()):
            param_k.data.mul_(momentum).add_((1 - momentum) * param_q.detach().data)
    return loss.item()


def tiny_models(depth=1, dim=48, heads=3, hidden=96, grid=4, out_dim=64, head_hidden=32, bottleneck=16,
                norm_last_layer=True, seed=0):
    """(student, teacher) of a tiny DINO: the teacher a copy of the student, every tensor non-trivial."""
    torch.manual_seed(seed)
    student = MultiCrop(VisionTransformer(depth=depth, dim=dim, heads=heads, hidden=hidden, grid=grid),
                        DINOHead(dim, out_dim, head_hidden, bottleneck, norm_last_layer))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in student.backbone.named_parameters():  # DINO-like scales, biases and norms not trivial
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
        for m in student.head.mlp:
            if isinstance(m, nn.Linear):
                m.bias.copy_(0.05 * torch.randn(m.bias.shape, generator=g))
    teacher = MultiCrop(VisionTransformer(depth=depth, dim=dim, heads=heads, hidden=hidden, grid=grid),
                        DINOHead(dim, out_dim, head_hidden, bottleneck, norm_last_layer))
    teacher.load_state_dict(student.state_dict())
    for p in teacher.parameters():
        p.requires_grad = False
    return student, teacher


class MaskedViT(VisionTransformer):
    """iBOT's ViT with masked image modelling: masked patch embeddings become `masked_embed` (prepare_tokens)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.masked_embed = nn.Parameter(torch.zeros(1, self.cls_token.shape[-1]))

    def forward(self, x, mask=None):
        b, _, h, w = x.shape
        x = self.patch_embed(x)  # (B, N, dim)
        if mask is not None:
            x = torch.where(mask.flatten(1)[..., None], self.masked_embed.to(x.dtype)[None], x)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(x.shape[1] - 1, h, w)
        for blk in self.blocks:
            x, _ = blk(x)
        return self.norm(x), None


class IBOTWrapper(nn.Module):
    """main_ibot.py's student/teacher call: the head on every token of the global crops (return_all_tokens), and
    on the CLS token of the local crops."""

    def __init__(self, backbone: VisionTransformer, head: DINOHead):
        super().__init__()
        self.backbone, self.head = backbone, head

    def forward(self, crops, masks=None):
        x = torch.cat(crops)
        tokens = self.backbone(x, torch.cat(masks))[0] if masks is not None else self.backbone(x)[0]
        out = self.head(tokens)  # (n * B, 1 + N, K)
        return out[:, 0], out[:, 1:]

    def local_cls(self, crops):
        return self.head(self.backbone(torch.cat(crops))[0][:, 0])


class IBOTLoss(nn.Module):
    """main_ibot.py iBOTLoss with one teacher temperature schedule for both terms (iBOT's defaults agree)."""

    def __init__(self, out_dim, n_crops, teacher_temp_schedule, lambda2=1.0, student_temp=0.1, center_momentum=0.9):
        super().__init__()
        self.student_temp, self.center_momentum = student_temp, center_momentum
        self.n_crops, self.lambda2 = n_crops, lambda2
        self.register_buffer("center", torch.zeros(1, out_dim))
        self.register_buffer("center2", torch.zeros(1, 1, out_dim))
        self.teacher_temp_schedule = np.asarray(teacher_temp_schedule)

    def forward(self, student_output, teacher_output, student_local_cls, student_mask, epoch):
        student_cls, student_patch = student_output
        teacher_cls, teacher_patch = teacher_output
        if student_local_cls is not None:
            student_cls = torch.cat([student_cls, student_local_cls])
        student_cls_c = (student_cls / self.student_temp).chunk(self.n_crops)
        student_patch_c = (student_patch / self.student_temp).chunk(2)
        temp = self.teacher_temp_schedule[epoch]
        teacher_cls_c = F.softmax((teacher_cls - self.center) / temp, dim=-1).detach().chunk(2)
        teacher_patch_c = F.softmax((teacher_patch - self.center2) / temp, dim=-1).detach().chunk(2)
        loss1, terms1, loss2, terms2 = 0, 0, 0, 0
        for q in range(2):
            for v in range(len(student_cls_c)):
                if v == q:
                    per_patch = torch.sum(-teacher_patch_c[q] * F.log_softmax(student_patch_c[v], dim=-1), dim=-1)
                    mask = student_mask[v].flatten(-2, -1).float()
                    loss2 += (torch.sum(per_patch * mask, dim=-1) / mask.sum(dim=-1).clamp(min=1.0)).mean()
                    terms2 += 1
                else:
                    loss1 += torch.sum(-teacher_cls_c[q] * F.log_softmax(student_cls_c[v], dim=-1), dim=-1).mean()
                    terms1 += 1
        loss1, loss2 = loss1 / terms1, loss2 / terms2 * self.lambda2
        self.update_center(teacher_cls, teacher_patch)
        return loss1 + loss2, loss1.item(), (loss2 / self.lambda2).item()

    @torch.no_grad()
    def update_center(self, teacher_cls, teacher_patch):
        m = self.center_momentum
        self.center = self.center * m + teacher_cls.mean(0, keepdim=True) * (1 - m)
        patch_center = torch.sum(teacher_patch.mean(1), dim=0, keepdim=True) / len(teacher_patch)
        self.center2 = self.center2 * m + patch_center * (1 - m)


def ibot_step(student, teacher, loss_fn, optimizer, crops, masks, epoch, lr, wd, momentum, clip_grad=3.0,
              freeze_last_layer=1, grads: dict | None = None) -> tuple[float, float, float]:
    """One iteration of main_ibot.py train_one_epoch (fp32, one process): (loss, CLS term, patch term)."""
    set_schedule(optimizer, lr, wd)
    teacher_output = teacher(crops[:2])
    student_output = student(crops[:2], masks)
    local_cls = student.local_cls(crops[2:]) if len(crops) > 2 else None
    loss, cls, patch = loss_fn(student_output, teacher_output, local_cls, masks, epoch)
    student_update(student, optimizer, loss, epoch, clip_grad, freeze_last_layer, grads)
    teacher_params = dict(teacher.named_parameters())
    with torch.no_grad():  # the EMA over the names both have: not the student's masked_embed
        for name, param_q in student.named_parameters():
            if name in teacher_params:
                teacher_params[name].data.mul_(momentum).add_((1 - momentum) * param_q.detach().data)
    return loss.item(), cls, patch


def tiny_ibot_models(depth=1, dim=48, heads=3, hidden=96, grid=4, out_dim=64, head_hidden=32, bottleneck=16, seed=0):
    """(student, teacher) of a tiny iBOT: tiny_models' weights, the student's masked_embed non-zero (so that the
    test sees it used), the teacher without one."""
    student_dino, _ = tiny_models(depth, dim, heads, hidden, grid, out_dim, head_hidden, bottleneck, seed=seed)
    student = IBOTWrapper(MaskedViT(depth=depth, dim=dim, heads=heads, hidden=hidden, grid=grid),
                          DINOHead(dim, out_dim, head_hidden, bottleneck))
    sd = student_dino.state_dict()
    g = torch.Generator().manual_seed(seed + 1)
    student.load_state_dict(sd | {"backbone.masked_embed": 0.1 * torch.randn(1, dim, generator=g)})
    teacher = IBOTWrapper(VisionTransformer(depth=depth, dim=dim, heads=heads, hidden=hidden, grid=grid),
                          DINOHead(dim, out_dim, head_hidden, bottleneck))
    teacher.load_state_dict(sd)
    for p in teacher.parameters():
        p.requires_grad = False
    return student, teacher
