"""`python -m convert.dino_to_flax` against hostile .pth files, each built from a valid synthetic checkpoint (the
1-block ViT reference, torchvision's ResNet-50 layout): a refusal is exactly one stderr line naming the file and
the key, exit code 2, no --out, and the input file unchanged. float16/bfloat16/float64 weights, strided views and
the legacy (pre-zip) file format are accepted and converted to float32."""

import hashlib
import warnings

import numpy as np
import pytest

from convert import dino_names, dino_to_flax
from vitjax import vit

torch = pytest.importorskip("torch")
from convert.torch_reference import random_reference  # noqa: E402
from convert.torch_resnet_reference import resnet50_state_dict  # noqa: E402

QKV = "blocks.0.attn.qkv.weight"
MUST = "weights must be dense float tensors"


@pytest.fixture(scope="module")
def vit_sd():
    return random_reference(depth=1, seed=0).state_dict()


@pytest.fixture(scope="module")
def r50_sd():
    return resnet50_state_dict(0)


def with_(sd, key, value):
    return {**sd, key: value}


def quantized(t):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's deprecation notice for quantized dtypes
        return torch.quantize_per_tensor(t, 0.1, 0, torch.qint8)


def sparse_csr(t):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return t.to_sparse_csr()


def nested(t):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "nested tensors are in prototype stage"
        return torch.nested.nested_tensor([t[:2], t[:3]])


def sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(args):
    try:
        return dino_to_flax.main([str(a) for a in args])
    except SystemExit as e:  # argparse
        return e.code


def assert_refused(capsys, tmp_path, obj, message, extra=()):
    ckpt = tmp_path / "hostile.pth"
    torch.save(obj, ckpt)
    digest, out = sha256(ckpt), tmp_path / "out"
    code = run(["--checkpoint", ckpt, "--out", out, *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert err == f"dino_to_flax: error: {ckpt}: {message}\n"
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]
    assert sha256(ckpt) == digest


# -- 1. entries that are not dense float tensors -----------------------------------------------------------------
NOT_DENSE_FLOAT = {
    "sparse-coo": (lambda sd: with_(sd, QKV, sd[QKV].to_sparse()), f"not dense tensors: {QKV} (sparse_coo)"),
    "sparse-csr": (lambda sd: with_(sd, QKV, sparse_csr(sd[QKV])), f"not dense tensors: {QKV} (sparse_csr)"),
    "nested": (lambda sd: with_(sd, QKV, nested(sd[QKV])), f"not dense tensors: {QKV} (nested)"),
    "quantized": (lambda sd: with_(sd, QKV, quantized(sd[QKV])), f"not float tensors: {QKV} (quantized qint8)"),
    "int": (lambda sd: with_(sd, QKV, sd[QKV].to(torch.int32)), f"not float tensors: {QKV} (int32)"),
    "bool": (lambda sd: with_(sd, QKV, sd[QKV] > 0), f"not float tensors: {QKV} (bool)"),
    "complex": (lambda sd: with_(sd, QKV, sd[QKV].to(torch.complex64)), f"not float tensors: {QKV} (complex64)"),
    "meta": (lambda sd: with_(sd, QKV, torch.empty(sd[QKV].shape, device="meta")),
             f"tensors without values: {QKV} (meta)"),
    "list": (lambda sd: with_(sd, QKV, sd[QKV].tolist()[:2]), f"not tensors: {QKV} (list)"),
    "mixed": (lambda sd: {**sd, QKV: sd[QKV].to_sparse(), "pos_embed": sd["pos_embed"] > 0, "cls_token": "x"},
              f"not tensors: cls_token (str); not float tensors: pos_embed (bool); "
              f"not dense tensors: {QKV} (sparse_coo)"),
}


@pytest.mark.parametrize("case", list(NOT_DENSE_FLOAT))
def test_entries_that_are_not_dense_float_tensors(case, vit_sd, tmp_path, capsys):
    build, message = NOT_DENSE_FLOAT[case]
    assert_refused(capsys, tmp_path, build(vit_sd), f"{MUST}; {message}")


# -- 2. non-finite values -------------------------------------------------------------------------------------------
def _poke(t, value, dtype=None):
    t = t.clone() if dtype is None else t.to(dtype)
    t.view(-1)[7] = value
    return t


NON_FINITE = {
    "nan": (lambda sd: with_(sd, QKV, _poke(sd[QKV], float("nan"))), f"tensors with NaN or Inf values: {QKV}"),
    "inf": (lambda sd: with_(sd, "norm.bias", _poke(sd["norm.bias"], float("-inf"))),
            "tensors with NaN or Inf values: norm.bias"),
    "float16-inf": (lambda sd: with_(sd, QKV, _poke(sd[QKV], float("inf"), torch.float16)),
                    f"tensors with NaN or Inf values: {QKV}"),
    "float64-overflow": (lambda sd: with_(sd, QKV, _poke(sd[QKV], 1e300, torch.float64)),
                         f"values beyond float32's range (|x| > 3.4e38): {QKV}"),
}


@pytest.mark.parametrize("case", list(NON_FINITE))
def test_non_finite_weights(case, vit_sd, tmp_path, capsys):
    build, message = NON_FINITE[case]
    assert_refused(capsys, tmp_path, build(vit_sd), message)


# -- 3. ResNet-50 BatchNorm statistics ------------------------------------------------------------------------------
BN = "layer1.0.bn1.running_var"
BATCHNORM = {
    "negative-var": (lambda sd: with_(sd, BN, -sd[BN]), "cnn24",
                     f"BatchNorm running variances must be >= 0: {BN} (min -1.5)"),
    "one-negative-var-outside-the-cut": (
        lambda sd: with_(sd, "layer4.2.bn3.running_var", _poke(sd["layer4.2.bn3.running_var"], -0.25)), "cnn24",
        "BatchNorm running variances must be >= 0: layer4.2.bn3.running_var (min -0.25)"),
    "negative-var-cnn32": (lambda sd: with_(sd, "layer3.1.bn2.running_var", -sd["layer3.1.bn2.running_var"]),
                           "cnn32", "BatchNorm running variances must be >= 0: layer3.1.bn2.running_var (min -1.5)"),
    "nan-var": (lambda sd: with_(sd, BN, _poke(sd[BN], float("nan"))), "cnn24",
                f"tensors with NaN or Inf values: {BN}"),
    "int-weight": (lambda sd: with_(sd, "conv1.weight", sd["conv1.weight"].to(torch.int64)), "cnn24",
                   f"{MUST}; not float tensors: conv1.weight (int64)"),
}


@pytest.mark.parametrize("case", list(BATCHNORM))
def test_resnet_statistics_and_weights(case, r50_sd, tmp_path, capsys):
    build, arch, message = BATCHNORM[case]
    assert_refused(capsys, tmp_path, build(r50_sd), message, ["--arch", arch])


# -- 4. structure: wrappers, keys, shapes ---------------------------------------------------------------------------
STRUCTURE = {
    "tensor-not-dict": (lambda sd: sd[QKV], "not a checkpoint: the file holds a Tensor, not a dict of tensors"),
    "list-not-dict": (lambda sd: list(sd.values()), "not a checkpoint: the file holds a list, not a dict of tensors"),
    "empty-dict": (lambda sd: {}, "not a checkpoint: no dict of tensors found"),
    "dict-of-non-tensors": (lambda sd: {"epoch": 3, "arch": "vit_small", "lr": [0.1]},
                            f"{MUST}; not tensors: arch (str), epoch (int), lr (list)"),
    "nested-wrappers": (lambda sd: {"state_dict": {"model": sd}}, f"{MUST}; not tensors: state_dict (dict)"),
    "teacher-not-dict": (lambda sd: {"teacher": sd[QKV], "student": sd},
                         "not a checkpoint: its teacher is a Tensor, not a dict of tensors"),
    "duplicate-after-module": (lambda sd: {**sd, f"module.{QKV}": sd[QKV]},
                               f"two entries for {QKV}: {QKV} and module.{QKV}"),
    "newline-in-key": (lambda sd: {**sd, "blocks.0.x\ndino_to_flax: ok": sd[QKV]},
                       "a key that is not a state_dict name: 'blocks.0.x\\ndino_to_flax: ok' (27 characters)"),
    "non-string-key": (lambda sd: {**sd, 7: sd[QKV]}, "a key that is not a string: 7 (int)"),
    "5000-digit-block-index": (lambda sd: {**sd, "blocks." + "9" * 5000 + ".x": sd[QKV]},
                               "a key that is not a state_dict name: 'blocks." + "9" * 53 + "'... (5009 characters)"),
    "too-many-blocks": (lambda sd: {**sd, "blocks.99.x": sd[QKV]},
                        "the checkpoint has 100 blocks; ViT-S/8 has at most 12"),
    "huge-stride-0-view": (lambda sd: with_(sd, "pos_embed", torch.zeros(1).expand(10**12)),  # a 1 kB file
                           "not a DINO ViT-S/8 (1 blocks) state_dict: mis-shaped 1 keys: pos_embed (1000000000000,) "
                           "(expected (1, 785, 384))"),
    "wrong-big-shape": (lambda sd: with_(sd, QKV, torch.zeros(1152, 384 * 8)),
                        f"not a DINO ViT-S/8 (1 blocks) state_dict: mis-shaped 1 keys: {QKV} (1152, 3072) "
                        "(expected (1152, 384))"),
}


@pytest.mark.parametrize("case", list(STRUCTURE))
def test_malformed_structure(case, vit_sd, tmp_path, capsys):
    build, message = STRUCTURE[case]
    assert_refused(capsys, tmp_path, build(vit_sd), message)


# -- accepted: other float dtypes, strided views, the legacy format -------------------------------------------------
ACCEPTED = {
    "float16": lambda sd: {k: v.half() for k, v in sd.items()},
    "bfloat16": lambda sd: {k: v.bfloat16() for k, v in sd.items()},
    "float64": lambda sd: {k: v.double() for k, v in sd.items()},
    "strided-views": lambda sd: {k: (v.t().contiguous().t() if v.ndim == 2 else v) for k, v in sd.items()},
}


@pytest.mark.parametrize("case", [*ACCEPTED, "legacy-format"])
def test_float_dtypes_views_and_legacy_files_convert_to_float32(case, vit_sd, tmp_path, capsys):
    sd = ACCEPTED.get(case, dict)(vit_sd)
    ckpt, out = tmp_path / "ok.pth", tmp_path / "out"
    torch.save(sd, ckpt, _use_new_zipfile_serialization=case != "legacy-format")
    assert run(["--checkpoint", ckpt, "--out", out]) == 0, capsys.readouterr().err
    params, config = vit.load(out)
    want = dino_names.from_dino({k: v.float().numpy() for k, v in sd.items()}, config)
    got, want = vit.flatten(params), vit.flatten(want)
    assert got.keys() == want.keys()
    for k in got:
        assert np.asarray(got[k]).dtype == np.float32
        np.testing.assert_array_equal(np.asarray(got[k]), want[k], err_msg=k)
