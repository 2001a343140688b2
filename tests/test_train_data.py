"""VOC reading with every bad-data refusal, augmentation alignment, and loader determinism."""

import shutil

import numpy as np
import pytest

from train.datasets import augment as aug
from train.datasets import loader as loader_lib
from train.datasets import synthetic_voc
from train.datasets import voc


@pytest.fixture()
def data(tmp_path):
    return synthetic_voc.write(tmp_path / "voc", size=64, counts=(("train", 3), ("val", 2), ("test", 1)))


def test_reads_a_split(data):
    names = voc.read_class_names(data)
    assert names[0] == "_background_" and len(names) == 7
    split = voc.load_split(data, "train")
    assert len(split) == 3 and split.files == ("0000", "0001", "0002")
    assert split.images[0].shape == (64, 64, 3) and split.images[0].dtype == np.uint8
    assert split.labels[0].shape == (64, 64) and split.labels[0].min() == -1


def test_refuses_missing_label_file(data):
    (data / "train" / "SegmentationClass" / "0001.npy").unlink()
    with pytest.raises(voc.DatasetError, match=r"missing label file .*0001\.npy for image 0001\.png"):
        voc.load_split(data, "train")


def test_refuses_size_mismatch(data):
    np.save(data / "train" / "SegmentationClass" / "0002.npy", np.zeros((64, 48), np.int32))
    with pytest.raises(voc.DatasetError, match=r"size mismatch: image .*0002\.png is 64x64, label 0002\.npy is 48x64"):
        voc.load_split(data, "train")


@pytest.mark.parametrize("bad", [7, -2])
def test_refuses_label_ids_outside_class_names(data, bad):
    label = np.zeros((64, 64), np.int32)
    label[3, 3] = bad
    np.save(data / "val" / "SegmentationClass" / "0000.npy", label)
    with pytest.raises(voc.DatasetError, match=rf"label ids \[{bad}\] are outside class_names.txt \(-1..6\)"):
        voc.load_split(data, "val")


def test_refuses_empty_and_missing_splits(data):
    for f in (data / "test" / "JPEGImages").iterdir():
        f.unlink()
    with pytest.raises(voc.DatasetError, match="split 'test' is empty"):
        voc.load_split(data, "test")
    shutil.rmtree(data / "val")
    with pytest.raises(voc.DatasetError, match="split 'val' is missing"):
        voc.load_split(data, "val")


def test_class_names_with_or_without_ignore_line(data):
    (data / "class_names.txt").write_text("_background_\nduck\n")  # labelme2voc's class_names.txt
    assert voc.read_class_names(data) == ["_background_", "duck"]
    (data / "class_names.txt").write_text("__ignore__\n_background_\nduck\n")  # labelme's labels.txt
    assert voc.read_class_names(data) == ["_background_", "duck"]


def test_refuses_bad_class_names(data):
    (data / "class_names.txt").write_text("duck\n_background_\n")
    with pytest.raises(voc.DatasetError, match="the first class must be _background_ .* got 'duck'"):
        voc.read_class_names(data)
    (data / "class_names.txt").write_text("__ignore__\n_background_\n")
    with pytest.raises(voc.DatasetError, match="at least 2 are needed"):
        voc.read_class_names(data)
    (data / "class_names.txt").unlink()
    with pytest.raises(voc.DatasetError, match="class_names.txt is missing"):
        voc.read_class_names(data)


def test_refuses_resolution_not_multiple_of_8():
    with pytest.raises(voc.DatasetError, match="resolution must be a positive multiple of 8, got 100"):
        voc.check_resolution(100)
    voc.check_resolution(240)


ALWAYS = aug.AugmentConfig(p_crop=1, p_ssr=1, p_flip=1, p_bright=0, p_blur=0)


def _decode(image):
    """Nearest palette colour of every pixel -> class id."""
    d = ((image[:, :, None, :].astype(int) - synthetic_voc.PALETTE[None, None].astype(int)) ** 2).sum(-1)
    return d.argmin(-1)


@pytest.mark.parametrize("seed", range(6))
def test_geometric_transforms_keep_image_and_mask_aligned(seed):
    rng = np.random.default_rng(100 + seed)
    image, label = synthetic_voc.sample(rng, 96)
    label = _decode(image)  # every pixel's colour encodes its label
    img, lab = aug.augment(image, label, 64, np.random.default_rng(seed), ALWAYS)
    assert img.shape == (64, 64, 3) and lab.shape == (64, 64)
    assert set(np.unique(lab)) <= set(np.unique(label))  # nearest-neighbour only: no new label values
    # away from seams (where bilinear mixes two colours; up to 2x upsampling here, so a 3-pixel margin) every
    # pixel's colour decodes to its mask label
    r = 3
    pad = np.pad(lab, r, mode="edge")
    shifts = range(-r, r + 1)
    interior = np.all([pad[r + dy : 64 + r + dy, r + dx : 64 + r + dx] == lab for dy in shifts for dx in shifts], 0)
    assert interior.mean() > 0.4
    np.testing.assert_array_equal(_decode(img)[interior], lab[interior])
    small = aug.targets(lab, 64)
    np.testing.assert_array_equal(small, lab[4::8, 4::8])  # the centre pixel of each 8x8 patch


def test_photometric_transforms_leave_the_mask_alone():
    image, label = synthetic_voc.sample(np.random.default_rng(0), 64)
    cfg = aug.AugmentConfig(p_crop=0, p_ssr=0, p_flip=0, p_bright=1, p_blur=1)
    img, lab = aug.augment(image, label, 64, np.random.default_rng(1), cfg)
    np.testing.assert_array_equal(lab, label)
    assert not np.array_equal(img, image)


def test_loader_is_deterministic_and_worker_independent(data):
    split = voc.load_split(data, "train")
    runs = []
    for workers in (1, 3):
        ld = loader_lib.Loader(workers=workers, ahead=2)
        runs.append(list(ld.train_epoch(split, 32, batch_size=2, seed=5, epoch=3, epoch_size=7)))
        ld.close()
    assert len(runs[0]) == 3  # 7 // 2 full batches
    for (ia, la), (ib, lb) in zip(*runs):
        assert ia.shape == (2, 32, 32, 3) and la.shape == (2, 4, 4) and la.dtype == np.int32
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(la, lb)
    ld = loader_lib.Loader(workers=2)
    other = list(ld.train_epoch(split, 32, batch_size=2, seed=5, epoch=4, epoch_size=7))
    evals = list(ld.eval_batches(split, 32, batch_size=2))
    ld.close()
    assert not all(np.array_equal(a[0], b[0]) for a, b in zip(runs[0], other))
    assert [e[0].shape[0] for e in evals] == [2, 1]
    np.testing.assert_array_equal(evals[0][1][0], split.labels[0][8::16, 8::16])  # 64 -> 4: centres


def test_reads_voc_colour_png_labels_when_npy_is_absent(data):
    from vitjax.classes import voc_colormap

    label = voc.load_split(data, "val").labels[1]
    rgb = voc_colormap()[np.clip(label, 0, 255)]
    rgb[label == -1] = voc.VOID_COLOUR
    (data / "val" / "SegmentationClassPNG").mkdir()
    import cv2

    cv2.imwrite(str(data / "val" / "SegmentationClassPNG" / "0001.png"), rgb[:, :, ::-1])
    (data / "val" / "SegmentationClass" / "0001.npy").unlink()
    np.testing.assert_array_equal(voc.load_split(data, "val").labels[1], label)
    rgb[5, 7] = (1, 2, 3)
    cv2.imwrite(str(data / "val" / "SegmentationClassPNG" / "0001.png"), rgb[:, :, ::-1])
    with pytest.raises(voc.DatasetError, match=r"colour \(1, 2, 3\) at \(7, 5\) is not a class"):
        voc.load_split(data, "val")
