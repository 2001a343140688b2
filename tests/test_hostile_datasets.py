"""Hostile datasets: every bad VOC-layout dataset and every bad labelme folder is refused with ONE line naming the
file (and, for labelme, the shape), exit code 2, nothing written, no pre-existing file changed, and nothing else
on stderr: not libjpeg's "Premature end of JPEG file" / "Corrupt JPEG data", not libpng's errors, not OpenCV's
log. capfd captures file descriptor 2 itself, so a codec message that leaked would show.

VOC cases call what `train.run` reads a dataset with (read_class_names, then load_split of train/val/test); one
case runs `train.run.main` end to end. labelme cases run `train.make_dataset.main` in-process.
"""

import base64
import hashlib
import os
import json
import shutil
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from train import make_dataset
from train.datasets import synthetic_voc, voc
from vitjax.classes import voc_colormap

ROOT = Path(__file__).resolve().parents[1]
SIZE = 48
TRUNCATED_JPEG = "truncated JPEG: it ends before its end-of-image marker (FF D9), cut short or still being written"
FAR = "lies far outside the 16x16 image (more than one image size beyond its edge)"


def tree(path) -> dict:
    """{relative path: sha256} of every file under `path`."""
    path = Path(path)
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file() and not p.is_symlink()}


def nothing_printed(capfd):
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)


def one_line(capfd, code, expected):
    out, err = capfd.readouterr()
    assert code == 2, err
    assert "Traceback" not in err, err
    assert err.splitlines() == [expected], err
    assert err == expected + "\n"


def read_like_train_run(data) -> None:
    names = voc.read_class_names(data)
    for split in ("train", "val", "test"):
        voc.load_split(data, split, len(names))


def blurred_jpeg(size=SIZE, *params) -> bytes:
    """A JPEG whose first half OpenCV decodes into a frame filled with grey (with a libjpeg warning)."""
    rgb = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (size, size, 3)).astype(np.uint8), (5, 5), 2)
    flags = [cv2.IMWRITE_JPEG_QUALITY, 95, *params]
    return cv2.imencode(".jpg", rgb, flags)[1].tobytes()


def png_bytes(array) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def with_crc_fixed(png: bytearray, chunk: bytes, damage) -> bytes:
    """`damage` the data of the first `chunk` of a PNG and give it a matching CRC: only a decoder can tell."""
    i = 8
    while True:
        length, kind = int.from_bytes(png[i:i + 4], "big"), bytes(png[i + 4:i + 8])
        if kind == chunk:
            damage(png, i + 8, length)
            png[i + 8 + length:i + 12 + length] = zlib.crc32(bytes(png[i + 4:i + 8 + length])).to_bytes(4, "big")
            return bytes(png)
        i += 12 + length


@pytest.fixture()
def data(tmp_path):
    return synthetic_voc.write(tmp_path / "voc", size=SIZE, counts=(("train", 2), ("val", 1), ("test", 1)))


def npy(d, stem="0000", split="train"):
    return d / split / "SegmentationClass" / f"{stem}.npy"


def img(d, stem="0000", split="train"):
    return d / split / "JPEGImages" / f"{stem}.png"


def _label_with(d, value, dtype=np.int32):
    label = np.load(npy(d)).astype(dtype)
    label[6, 9] = value
    np.save(npy(d), label)
    return npy(d)


def _as_jpeg(d, data: bytes):
    img(d).unlink()
    path = d / "train" / "JPEGImages" / "0000.jpg"
    path.write_bytes(data)
    return path


def _png_labels(d, stem="0000"):
    """The sample's label as a VOC colour-map PNG instead of the .npy; (path, rgb) for the case to spoil."""
    label = np.load(npy(d, stem))
    rgb = voc_colormap()[np.clip(label, 0, 255)]
    rgb[label == -1] = voc.VOID_COLOUR
    npy(d, stem).unlink()
    folder = d / "train" / "SegmentationClassPNG"
    folder.mkdir(exist_ok=True)
    return folder / f"{stem}.png", rgb


def _png_label_with(d, colour):
    path, rgb = _png_labels(d)
    rgb[6, 9] = colour
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    return path


def _class_names(d, raw: bytes):
    (d / "class_names.txt").write_bytes(raw)
    return d / "class_names.txt"


def case_npy_id_200(d):
    p = _label_with(d, 200)
    return (f"{p}: label ids [200] are outside class_names.txt (-1..6), the first at (9, 6): ids 0..6 are the "
            "classes, -1 is ignore")


def case_npy_voc_ignore_255(d):
    label = np.load(npy(d))
    np.save(npy(d), np.where(label == -1, 255, label).astype(np.uint8))  # VOC's ignore index in a uint8 map
    p = npy(d)
    return (f"{p}: label ids [255] are outside class_names.txt (-1..6), the first at (0, 0): ids 0..6 are the "
            "classes, -1 is ignore (255 is VOC's ignore index; here the ignore id is -1)")


def case_npy_int64_wraps_to_a_class(d):
    p = _label_with(d, 2**32 + 3, np.int64)  # .astype(int32) made it 3 (sign) before
    return (f"{p}: label ids [4294967299] are outside class_names.txt (-1..6), the first at (9, 6): ids 0..6 are "
            "the classes, -1 is ignore")


def case_png_colour_of_voc_id_200(d):
    c = tuple(int(v) for v in voc_colormap()[200])
    p = _png_label_with(d, c)
    return (f"{p}: colour {c} at (9, 6) is class id 200 of the VOC colour map, outside class_names.txt (0..6) and "
            "not the ignore colour (224, 224, 192)")


def case_png_unknown_colour(d):
    p = _png_label_with(d, (1, 2, 3))
    return (f"{p}: colour (1, 2, 3) at (9, 6) is not a class of class_names.txt in the VOC colour map: label ids "
            "outside class_names.txt")


def case_png_grey_level_ids(d):
    path, _ = _png_labels(d)
    ids = np.clip(np.load(npy(d, "0001")), 0, 6).astype(np.uint8)
    cv2.imwrite(str(path), ids)  # class ids as grey levels
    y, x = np.argwhere(ids > 0)[0]
    v = ids[y, x]
    return (f"{path}: colour ({v}, {v}, {v}) at ({x}, {y}) is not a class of class_names.txt in the VOC colour "
            "map: label ids outside class_names.txt (class ids as grey levels? label PNGs hold VOC colour-map colours)")


def case_png_16_bit_mask(d):
    path, _ = _png_labels(d)
    cv2.imwrite(str(path), np.clip(np.load(npy(d, "0001")), 0, 6).astype(np.uint16))  # read as all 0 before
    return (f"{path}: a 16-bit PNG; label PNGs are 8-bit VOC colour-map images (class ids as numbers go in "
            "SegmentationClass/0000.npy)")


def case_truncated_jpeg(d):
    data = blurred_jpeg()
    p = _as_jpeg(d, data[: len(data) // 2])
    with voc._codec_messages():  # the hazard: cv2.imread returns a grey-filled frame (libjpeg only warns)
        grey = cv2.imread(str(p), cv2.IMREAD_COLOR)
    assert grey is not None and (grey == 128).all(-1).mean() > 0.3
    return f"cannot read image {p}: {TRUNCATED_JPEG}"


def case_jpeg_without_its_last_two_bytes(d):
    p = _as_jpeg(d, blurred_jpeg()[:-2])
    return f"cannot read image {p}: {TRUNCATED_JPEG}"


def case_jpeg_corrupt_in_the_middle(d):
    data = bytearray(blurred_jpeg())
    m = len(data) // 2
    data[m:m + 40] = b"\xff\xd3" * 20  # restart markers out of sequence: libjpeg warns, decodes a damaged frame
    p = _as_jpeg(d, bytes(data))
    return (f"cannot read image {p}: damaged image data (the decoder said: Corrupt JPEG data: premature end of "
            "data segment)")


def case_truncated_png(d):
    data = img(d).read_bytes()
    img(d).write_bytes(data[: len(data) // 2])
    return (f"cannot read image {img(d)}: truncated PNG: it ends inside its 'IDAT' chunk, cut short or still "
            "being written")


def case_png_bad_data_good_crc(d):
    def damage(png, start, length):
        png[start + 2:start + length] = b"\x07" * (length - 2)  # past the zlib header: not deflate data
    img(d).write_bytes(with_crc_fixed(bytearray(img(d).read_bytes()), b"IDAT", damage))
    return f"cannot read image {img(d)}: cannot decode it (libpng error: IDAT: invalid block type)"


def case_png_header_claims_100000_square(d):
    def damage(png, start, length):
        png[start:start + 8] = (100000).to_bytes(4, "big") * 2
    img(d).write_bytes(with_crc_fixed(bytearray(img(d).read_bytes()), b"IHDR", damage))
    return (f"cannot read image {img(d)}: its header says 100000x100000 pixels (at most 20000 a side): damaged or "
            "not a frame")


def case_text_file_as_image(d):
    img(d).write_text("not an image\n")
    return f"cannot read image {img(d)}: not an image OpenCV can decode (it starts with 6e 6f 74 20 61 6e 20 69)"


def case_empty_image(d):
    img(d).write_bytes(b"")
    return f"cannot read image {img(d)}: the file is empty (0 bytes)"


def case_image_is_a_directory(d):
    img(d).unlink()
    img(d).mkdir()
    return f"cannot read image {img(d)}: Is a directory"


def case_broken_symlink_image(d):
    img(d).unlink()
    img(d).symlink_to(d / "nowhere.png")  # OpenCV logged a WARN line of its own before
    return f"cannot read image {img(d)}: No such file or directory"


def case_class_names_duplicate(d):
    p = _class_names(d, b"_background_\nyellow-lane\nwhite-lane\nduck\nsign\nduck\nhand\n")
    return f"{p} has duplicate class names or a misplaced __ignore__: 'duck' is listed 2 times"


def case_class_names_empty_line_inside(d):
    p = _class_names(d, b"_background_\nyellow-lane\n\nwhite-lane\nduckiebot\nsign\nduck\nhand\n")
    return f"{p} line 3 is empty: a class id is its line's index, so an empty line would shift every id after it"


def case_class_names_not_utf8(d):
    p = _class_names(d, "_background_\ncaf\xe9\n".encode("latin-1"))  # a UnicodeDecodeError traceback before
    return f"{p} is not UTF-8 text (byte 0xe9 at offset 16)"


def case_class_names_ignore_not_first(d):
    p = _class_names(d, b"_background_\n__ignore__\nduck\n")
    return f"{p} has duplicate class names or a misplaced __ignore__: __ignore__ may only be the first line"


def case_mask_of_another_size(d):
    np.save(npy(d), np.zeros((SIZE, SIZE - 8), np.int32))
    return f"size mismatch: image {img(d)} is 48x48, label 0000.npy is 40x48 (WxH)"


def case_two_images_of_one_stem(d):
    shutil.copy(img(d), d / "train" / "JPEGImages" / "0000.jpg")  # read twice, one label, before
    return (f"{d / 'train' / 'JPEGImages'}: two images of one sample, 0000.jpg and 0000.png (both would take label "
            "0000): keep one")


def case_label_without_its_image(d):
    img(d, "0001").unlink()  # its sample silently dropped before
    return (f"{npy(d, '0001')}: a label without its image (no 0001.jpg, .jpeg or .png in "
            f"{d / 'train' / 'JPEGImages'}; 1 such label(s))")


def case_empty_npy(d):
    npy(d).write_bytes(b"")  # EOFError traceback before
    return f"cannot read label file {npy(d)}: it is empty"


def case_npz_named_npy(d):
    np.savez(d / "x.npz", label=np.load(npy(d)))  # AttributeError traceback before
    (d / "x.npz").replace(npy(d))
    return f"cannot read label file {npy(d)}: it is an .npz archive, not one .npy array"


def case_npy_header_claims_huge(d):
    header = "{'descr': '<i4', 'fortran_order': False, 'shape': (100000, 100000), }"
    header += " " * (117 - len(header)) + "\n"  # MemoryError (37 GiB) before
    npy(d).write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + bytes(64))
    return (f"cannot read label file {npy(d)}: truncated, 64 bytes of data where its header's int32 "
            "(100000, 100000) needs 40000000000")


def case_truncated_npy(d):
    data = npy(d).read_bytes()
    npy(d).write_bytes(data[:-100])
    return (f"cannot read label file {npy(d)}: truncated, 9116 bytes of data where its header's int32 (48, 48) "
            "needs 9216")


def case_pickle_as_npy(d):
    npy(d).write_bytes(b"\x80\x04\x95\x06\x00\x00\x00\x00\x00\x00\x00]\x94K\x01a.")
    return f"cannot read label file {npy(d)}: not a .npy array (it starts with 80 04 95 06 00 00)"


VOC_CASES = {name[5:]: f for name, f in sorted(globals().items()) if name.startswith("case_")}


@pytest.mark.parametrize("case", sorted(VOC_CASES))
def test_hostile_voc_dataset_is_one_line(case, data, capfd):
    expected = VOC_CASES[case](data)
    capfd.readouterr()
    before = tree(data)
    with pytest.raises(voc.DatasetError) as e:
        read_like_train_run(data)
    assert str(e.value) == expected
    assert "\n" not in str(e.value)
    nothing_printed(capfd)  # no codec or OpenCV line on fd 2
    assert tree(data) == before


def test_train_run_refuses_a_truncated_jpeg_with_one_line(data, tmp_path, capfd):
    from train import run

    path = _as_jpeg(data, blurred_jpeg()[: len(blurred_jpeg()) // 2])
    before = tree(data)
    capfd.readouterr()
    code = run.main(["--data", str(data), "--out", str(tmp_path / "run"), "--init", "random", "--blocks", "1",
                     "--resolution", "32"])
    one_line(capfd, code, f"train.run: error: cannot read image {path}: {TRUNCATED_JPEG}")
    assert tree(data) == before


@pytest.mark.parametrize("extra", ["progressive", "restart-markers", "bytes-after-eoi", "hidden-appledouble",
                                   "bom-class-names", "bool-npy"])
def test_unusual_but_valid_data_is_read(extra, data, capfd):
    if extra == "progressive":
        _as_jpeg(data, blurred_jpeg(SIZE, cv2.IMWRITE_JPEG_PROGRESSIVE, 1))
    elif extra == "restart-markers":
        _as_jpeg(data, blurred_jpeg(SIZE, cv2.IMWRITE_JPEG_RST_INTERVAL, 1))
    elif extra == "bytes-after-eoi":
        _as_jpeg(data, blurred_jpeg() + b"\x00" * 32)
    elif extra == "hidden-appledouble":
        (data / "train" / "JPEGImages" / "._0000.png").write_bytes(b"\x00\x05\x16\x07" + bytes(60))
    elif extra == "bom-class-names":
        _class_names(data, (data / "class_names.txt").read_text().encode("utf-8-sig"))
    else:
        np.save(npy(data), np.load(npy(data)) > 0)
    capfd.readouterr()
    read_like_train_run(data)
    assert voc.load_split(data, "train").files == ("0000", "0001")
    nothing_printed(capfd)


def test_the_bundled_dataset_is_read_without_a_word():
    read_like_train_run(ROOT / "data" / "duckietown_sim")


# ---------------------------------------------------------------- labelme

GOOD = {"label": "duck", "points": [[2, 2], [10, 2], [10, 10]], "shape_type": "polygon", "flags": {}}


def shape(points, kind="polygon"):
    return GOOD | {"points": points, "shape_type": kind}


def annotation(folder: Path, stem: str, shapes, size=(16, 16), image=None, **fields):
    """A labelme file of a grey 16x16 PNG (or `image`, bytes) embedded; `fields` replace or (None) drop keys."""
    if image is None:
        image = png_bytes(np.full((*size, 3), 90, np.uint8))
    doc = {"version": "5.0.1", "flags": {}, "shapes": shapes, "imagePath": f"{stem}.png",
           "imageData": base64.b64encode(image).decode(), "imageHeight": size[0], "imageWidth": size[1]}
    for key, value in fields.items():
        if value is None:
            doc.pop(key)
        else:
            doc[key] = value
    text = json.dumps(doc)  # NaN and Infinity as labelme's Python json.dump would write them
    (folder / f"{stem}.json").write_text(text)


SHAPE_CASES = {  # shape 1 of b.json -> the message after "b.json shape 1"
    "x 1e30": (shape([[1e30, 2], [10, 2], [10, 10]]), f": point 0 [1e+30, 2] {FAR}"),
    "x -1e30": (shape([[2, 2], [-1e30, 2], [10, 10]]), f": point 1 [-1e+30, 2] {FAR}"),
    "y NaN": (shape([[2, float("nan")], [10, 2], [10, 10]]),
              ": points must be a non-empty list of [x, y] number pairs, got [[2, NaN], [10, 2], [10, 10]]"),
    "x inf": (shape([[float("inf"), 2], [10, 2], [10, 10]]),
              ": points must be a non-empty list of [x, y] number pairs, got [[Infinity, 2], [10, 2], [10, 10]]"),
    "x 400-digit integer": (shape([[10**400, 2], [10, 2], [10, 10]]),
                            f": point 0 [1{'0' * 45}... {FAR}"),  # OverflowError traceback before
    "circle radius 1e12": (shape([[8, 8], [1e12, 8]], "circle"), f": point 1 [1000000000000.0, 8] {FAR}"),
    "circle radius 1e30 leftwards": (shape([[8, 8], [-1e30, 8]], "circle"), f": point 1 [-1e+30, 8] {FAR}"),
    "circle one point": (shape([[8, 8]], "circle"), ": a circle takes 2 points, got 1"),
    "circle radius as a number": (shape([[8, 8], [-3]], "circle"),
                                  ": points must be a non-empty list of [x, y] number pairs, got [[8, 8], [-3]]"),
    "polygon 2 points": (shape([[2, 2], [10, 10]]), ": a polygon takes at least 3 points, got 2"),
    "polygon 1 point": (shape([[2, 2]]), ": a polygon takes at least 3 points, got 1"),
    "rectangle 3 points": (shape([[2, 2], [10, 10], [4, 4]], "rectangle"), ": a rectangle takes 2 points, got 3"),
    "point 2 points": (shape([[2, 2], [10, 10]], "point"), ": a point takes 1 point, got 2"),
    "line 1 point": (shape([[2, 2]], "line"), ": a line takes at least 2 points, got 1"),
    "points strings": (shape([["2", "2"], ["10", "2"], ["10", "10"]]),
                       ': points must be a non-empty list of [x, y] number pairs, got [["2", "2"], ["10", "2"], '
                       '["10", "10"]]'),
    "points nested too deep": (shape([[[2, 2]], [[10, 2]], [[10, 10]]]),
                               ": points must be a non-empty list of [x, y] number pairs, got [[[2, 2]], [[10, 2]], "
                               "[[10, 10]]]"),
    "shape_type unknown": (shape([[2, 2], [10, 2], [10, 10]], "blob"),
                           ': unsupported shape_type "blob" (known: polygon, rectangle, circle, line, linestrip, '
                           'point)'),
    "shape_type mask": (shape([[2, 2], [10, 10]], "mask"),
                        ': unsupported shape_type "mask" (known: polygon, rectangle, circle, line, linestrip, point)'),
}

truncated = blurred_jpeg(16)[: len(blurred_jpeg(16)) // 2]
FILE_CASES = {  # b.json's fields -> the message after "b.json"
    "imageHeight missing": ({"imageHeight": None}, ": imageHeight is missing (labelme writes the image's size)"),
    "imageWidth missing": ({"imageWidth": None}, ": imageWidth is missing (labelme writes the image's size)"),
    "imageHeight 0": ({"imageHeight": 0}, ": imageHeight must be a whole number of pixels 1..20000, got 0"),
    "imageWidth -16": ({"imageWidth": -16}, ": imageWidth must be a whole number of pixels 1..20000, got -16"),
    "imageHeight 20001": ({"imageHeight": 20001}, ": imageHeight must be a whole number of pixels 1..20000, got 20001"),
    "imageWidth 1e30": ({"imageWidth": 1e30}, ": imageWidth must be a whole number of pixels 1..20000, got 1e+30"),
    "imageHeight string": ({"imageHeight": "16"}, ': imageHeight must be a whole number of pixels 1..20000, got "16"'),
    "imageHeight true": ({"imageHeight": True}, ": imageHeight must be a whole number of pixels 1..20000, got true"),
    "imageHeight 16.5": ({"imageHeight": 16.5}, ": imageHeight must be a whole number of pixels 1..20000, got 16.5"),
    "imageHeight not the image's": ({"imageHeight": 32}, ": imageHeight x imageWidth say 32x16 but the image "
                                    "(embedded imageData) is 16x16: the shapes were drawn on another image"),
    "imageData truncated JPEG": ({"imageData": base64.b64encode(truncated).decode()},
                                 f": cannot decode the image (embedded imageData): {TRUNCATED_JPEG}"),
    "imageData not an image": ({"imageData": base64.b64encode(b"hello, world").decode()},
                               ": cannot decode the image (embedded imageData): not an image OpenCV can decode (it "
                               "starts with 68 65 6c 6c 6f 2c 20 77)"),
}


def _labelme_refused(tmp_path, capfd, write_b, expected_tail):
    src = tmp_path / "ann"
    src.mkdir()
    annotation(src, "a", [GOOD])
    write_b(src)
    out = tmp_path / "voc"
    before = tree(tmp_path)
    capfd.readouterr()
    code = make_dataset.main(["labelme", "--in", str(src), "--out", str(out)])
    one_line(capfd, code, f"make_dataset: error: b.json{expected_tail}")
    assert not out.exists() and tree(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ann"]


@pytest.mark.parametrize("case", sorted(SHAPE_CASES))
def test_hostile_labelme_shape_is_one_line_naming_file_and_shape(case, tmp_path, capfd):
    bad, tail = SHAPE_CASES[case]
    _labelme_refused(tmp_path, capfd, lambda src: annotation(src, "b", [GOOD, bad]), " shape 1" + tail)


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_hostile_labelme_file_is_one_line_naming_the_file(case, tmp_path, capfd):
    fields, tail = FILE_CASES[case]
    _labelme_refused(tmp_path, capfd, lambda src: annotation(src, "b", [GOOD], **fields), tail)


def test_labelme_image_path_to_a_truncated_jpeg(tmp_path, capfd):
    def write_b(src):
        (src / "b.jpg").write_bytes(truncated)
        annotation(src, "b", [GOOD], imageData="", imagePath="b.jpg")
    tail = f": cannot decode the image ({tmp_path / 'ann' / 'b.jpg'}): {TRUNCATED_JPEG}"
    _labelme_refused(tmp_path, capfd, write_b, tail)


def test_labelme_json_nested_too_deep(tmp_path, capfd):
    def write_b(src):
        (src / "b.json").write_text("[" * 100000)
    _labelme_refused(tmp_path, capfd, write_b, ": not valid JSON (maximum recursion depth exceeded while decoding a "
                                              "JSON array from a unicode string)")


def test_labelme_edge_shapes_within_bounds_are_imported(tmp_path, capfd):
    """Points up to one image size beyond the edge, a zero-radius circle, a float imageHeight 16.0: accepted."""
    src = tmp_path / "ann"
    src.mkdir()
    edge = [shape([[-16, -16], [32, -16], [32, 32]]), shape([[8, 8], [8, 8]], "circle"),
            shape([[0, 0], [31.5, 31.5]], "rectangle"), shape([[1, 1], [5, 5], [9, 1]], "linestrip")]
    for i in range(3):
        annotation(src, f"f{i}", edge, imageHeight=16.0)
    assert make_dataset.main(["labelme", "--in", str(src), "--out", str(tmp_path / "voc")]) == 0
    out, err = capfd.readouterr()
    assert err == "" and "wrote" in out


def test_what_another_thread_prints_while_an_image_decodes_is_passed_on_and_refuses_nothing(monkeypatch, capfd):
    """The codecs' stderr is caught during a decode; a progress bar or a warning written meanwhile by someone
    else is not a codec complaint: the good image is kept and that text reaches stderr as written."""
    ok, data = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))
    real = cv2.imdecode

    def decode_beside_a_progress_bar(buf, flags):
        os.write(2, b"\r 45%|####      | 9/20\rhead epoch 1\n")
        return real(buf, flags)

    monkeypatch.setattr(voc.cv2, "imdecode", decode_beside_a_progress_bar)
    image, problem = voc.decode_image(data.tobytes())
    assert problem is None and image.shape == (16, 16, 3)
    assert capfd.readouterr().err == "\r 45%|####      | 9/20\rhead epoch 1\n"
