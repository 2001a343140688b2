"""A VOC-style segmentation split read into memory and validated before any training starts.

    DATA/class_names.txt                 `_background_` first (id 0), then one class per line (labelme2voc's
                                         file); a leading `__ignore__` line (labelme's labels.txt, id -1) is
                                         accepted and skipped
    DATA/<split>/JPEGImages/<name>.jpg   RGB frames (.jpg, .jpeg or .png)
    DATA/<split>/SegmentationClass/<name>.npy   int label map (H, W), same size as the image, ids in -1..C-1
    DATA/<split>/SegmentationClassPNG/<name>.png   used when the .npy is absent: class ids in the VOC colour map
                                         (`vitjax.classes.voc_colormap`), ignore in VOC's void colour (224, 224, 192)

Every problem is a `DatasetError` with a one-line message naming the file: a missing, non-UTF-8 or gapped
class_names.txt (an empty line between names would shift every id after it), a missing or empty split, an image
without its label file or a label file without its image, two images of one stem, an unreadable, truncated or
corrupt image or label (libjpeg's and libpng's own messages are caught, not printed: see `decode_image`), an
image/label size mismatch, label ids (or colour-map colours) outside class_names.txt, a 16-bit label PNG.
Hidden files (`._0001.jpg` of macOS, `.DS_Store`) in JPEGImages are skipped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import tempfile
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np

from vitjax.classes import BACKGROUND_NAME, IGNORE_COLOUR, IGNORE_NAME, voc_colormap
from vitjax.resolution import check_resolution as _check_resolution

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_IMAGE_SIDE = 20000  # pixels a side: larger is a damaged header or not a camera frame (and gigabytes decoded)


class DatasetError(ValueError):
    """Bad training data; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Split:
    name: str
    images: tuple  # of uint8 (H, W, 3) RGB
    labels: tuple  # of int32 (H, W), -1 = ignore
    files: tuple  # stem of each sample

    def __len__(self):
        return len(self.images)


def read_class_names(data_dir) -> list[str]:
    """Class names without `__ignore__`: index = class id (0 = `_background_`)."""
    path = Path(data_dir) / "class_names.txt"
    if not path.is_file():
        raise DatasetError(f"{path} is missing (one class name per line, {BACKGROUND_NAME} first)")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM (Windows editors) is not part of the first name
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path} is not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start})") from None
    except OSError as e:
        raise DatasetError(f"cannot read {path}: {e.strerror or e}") from None
    lines = [line.strip() for line in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()  # trailing empty lines shift nothing
    for number, line in enumerate(lines, 1):
        if not line:
            raise DatasetError(f"{path} line {number} is empty: a class id is its line's index, so an empty line "
                               "would shift every id after it")
    names = lines
    if names and names[0] == IGNORE_NAME:
        names = names[1:]
    if not names or names[0] != BACKGROUND_NAME:
        got = repr(names[0]) if names else "nothing"
        raise DatasetError(f"{path}: the first class must be {BACKGROUND_NAME} (after an optional {IGNORE_NAME}), "
                           f"got {got}")
    if len(names) < 2:
        raise DatasetError(f"{path} names {len(names)} class; at least 2 are needed")
    if IGNORE_NAME in names:
        raise DatasetError(f"{path} has duplicate class names or a misplaced {IGNORE_NAME}: {IGNORE_NAME} may only "
                           "be the first line")
    for name in names:
        if names.count(name) > 1:
            raise DatasetError(f"{path} has duplicate class names or a misplaced {IGNORE_NAME}: {name!r} is listed "
                               f"{names.count(name)} times")
    return names


# ---- images: checked whole before decoding, decoded with the codecs' own messages caught

_JPEG_TRUNCATED = "truncated JPEG: it ends before its end-of-image marker (FF D9), cut short or still being written"
_SOF = {*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)


def _size_problem(width: int, height: int) -> str | None:
    if width < 1 or height < 1 or max(width, height) > MAX_IMAGE_SIDE:
        return f"its header says {width}x{height} pixels (at most {MAX_IMAGE_SIDE} a side): damaged or not a frame"
    return None


def _jpeg_problem(data: bytes) -> str | None:
    """Walk the JPEG's segments (and the entropy-coded data after each SOS) to its EOI marker; what is wrong or
    None. libjpeg decodes a file cut short into a frame filled with grey, with a warning on stderr only."""
    n, i = len(data), 2
    while True:
        if i >= n:
            return _JPEG_TRUNCATED
        if data[i] != 0xFF:
            return f"corrupt JPEG: no marker at byte {i}"
        while i < n and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            return _JPEG_TRUNCATED
        marker, i = data[i], i + 1
        if marker == 0xD9:
            return None  # EOI; whatever follows (padding, a second picture) is not ours to judge
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            continue  # no length
        if i + 2 > n:
            return _JPEG_TRUNCATED
        length = int.from_bytes(data[i:i + 2], "big")
        if length < 2:
            return f"corrupt JPEG: segment FF {marker:02X} at byte {i - 2} has length {length}"
        if marker in _SOF:
            if i + 7 > n:
                return _JPEG_TRUNCATED
            problem = _size_problem(int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 3:i + 5], "big"))
            if problem:
                return problem
        i += length
        if i > n:
            return _JPEG_TRUNCATED
        if marker == 0xDA:  # entropy-coded data up to the next marker that is neither FF 00 nor a restart
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return _JPEG_TRUNCATED
                follow = data[j + 1]
                if follow == 0x00 or 0xD0 <= follow <= 0xD7:
                    i = j + 2
                elif follow == 0xFF:
                    i = j + 1
                else:
                    i = j
                    break


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(data: bytes) -> str | None:
    """Walk the PNG's chunks, checking each CRC, to IEND; what is wrong or None."""
    n, i, first, view = len(data), len(_PNG_SIGNATURE), True, memoryview(data)
    while True:
        if i + 8 > n:
            return "truncated PNG: it ends before its IEND chunk, cut short or still being written"
        length, kind = int.from_bytes(data[i:i + 4], "big"), data[i + 4:i + 8]
        name = kind.decode("latin-1")
        end = i + 12 + length
        if end > n:
            return f"truncated PNG: it ends inside its {name!r} chunk, cut short or still being written"
        if zlib.crc32(view[i + 4:i + 8 + length]) != int.from_bytes(data[end - 4:end], "big"):
            return f"corrupt PNG: its {name!r} chunk at byte {i} fails its CRC check"
        if first:
            if kind != b"IHDR" or length < 8:
                return "corrupt PNG: it does not start with an IHDR chunk"
            problem = _size_problem(int.from_bytes(data[i + 8:i + 12], "big"),
                                    int.from_bytes(data[i + 12:i + 16], "big"))
            if problem:
                return problem
            first = False
        if kind == b"IEND":
            return None
        i = end


_FD2 = threading.Lock()  # one redirection of file descriptor 2 at a time


@contextlib.contextmanager
def _codec_messages():
    """Yields a list that receives the lines C code (libjpeg, libpng, OpenCV's log) wrote on file descriptor 2
    meanwhile, which never reach the terminal: a refusal is the one line its caller writes."""
    said: list[str] = []
    with _FD2:
        try:
            if sys.stderr is not None:
                sys.stderr.flush()  # Python's own pending text goes where it was going
            saved = os.dup(2)
        except (OSError, ValueError):  # no stderr to take over: decode without
            yield said
            return
        try:
            with tempfile.TemporaryFile() as sink:
                os.dup2(sink.fileno(), 2)
                try:
                    yield said
                finally:
                    os.dup2(saved, 2)
                sink.seek(0)
                text = sink.read().decode("utf-8", "replace")
        finally:
            os.close(saved)
    # Another thread may have written to the terminal meanwhile (a progress bar, a warning): only the codecs'
    # own lines are kept; everything else goes on to the real stderr, late but whole.
    pieces = text.splitlines(keepends=True)  # a progress bar's "\r" too: what is passed on is passed on as written
    said += [p.strip() for p in pieces if _from_a_codec(p.strip())]
    others = "".join(p for p in pieces if not _from_a_codec(p.strip()))
    if others:
        os.write(2, others.encode())


# how libjpeg (its warnings and errors), libpng and OpenCV's image codecs start the lines they print
_CODEC_LINES = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid JPEG file structure", "Bogus ",
                "Unsupported JPEG", "Not a JPEG file", "JPEG datastream", "Huffman table", "Quantization table",
                "Inconsistent progression", "Application transferred too few scanlines", "libpng ", "[ WARN:",
                "[ERROR:", "imread_(", "OpenCV(")


def _from_a_codec(line: str) -> bool:
    return line.startswith(_CODEC_LINES)


def _benign(line: str) -> bool:
    return line.startswith("libpng warning:")  # e.g. "iCCP: known incorrect sRGB profile": pixels are fine


def decode_image(data: bytes, flags: int = cv2.IMREAD_COLOR) -> tuple[np.ndarray | None, str | None]:
    """(cv2.imdecode's array, None), or (None, what is wrong: one line). A JPEG or PNG is checked whole first
    (truncated, bad CRC, an absurd size); other formats are left to OpenCV. Whatever the codecs print while
    decoding is caught: a libjpeg warning ("Corrupt JPEG data", "Premature end of JPEG file") means a damaged
    frame and refuses it; a libpng warning does not."""
    if not data:
        return None, "the file is empty (0 bytes)"
    if data[:3] == b"\xff\xd8\xff":
        problem = _jpeg_problem(data)
    elif data[:8] == _PNG_SIGNATURE:
        problem = _png_problem(data)
    else:
        problem = None
    if problem:
        return None, problem
    raised = []
    with _codec_messages() as said:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        except cv2.error as e:  # e.g. more pixels than OpenCV's limit
            image = None
            raised.append(str(e).strip().splitlines()[-1].strip() if str(e).strip() else "cv2.error")
    complaints = [line if len(line) <= 200 else line[:197] + "..." for line in said + raised if not _benign(line)]
    if image is None:
        if complaints:
            return None, f"cannot decode it ({complaints[0]})"
        return None, f"not an image OpenCV can decode (it starts with {data[:8].hex(' ')})"
    if complaints:
        return None, f"damaged image data (the decoder said: {complaints[0]})"
    return image, None


def read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise DatasetError(f"cannot read {what} {path}: {e.strerror or type(e).__name__}") from None


def _read_image(path: Path) -> np.ndarray:
    bgr, problem = decode_image(read_bytes(path, "image"))
    if bgr is None:
        raise DatasetError(f"cannot read image {path}: {problem}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _size_mismatch(path: Path, image_shape, label_path: Path, label_shape) -> DatasetError:
    return DatasetError(f"size mismatch: image {path} is {image_shape[1]}x{image_shape[0]}, "
                        f"label {label_path.name} is {label_shape[1]}x{label_shape[0]} (WxH)")


def _npy_header(path: Path) -> tuple[tuple, np.dtype]:
    """(shape, dtype) from a .npy header, checked against the file's size, before any data is read."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            start = f.read(6)
            if start[:4] == b"PK\x03\x04":
                raise DatasetError(f"cannot read label file {path}: it is an .npz archive, not one .npy array")
            if start != fmt.MAGIC_PREFIX:
                what = "it is empty" if not start else f"not a .npy array (it starts with {start.hex(' ')})"
                raise DatasetError(f"cannot read label file {path}: {what}")
            f.seek(0)
            version = fmt.read_magic(f)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
            data_start, size = f.tell(), os.fstat(f.fileno()).st_size
    except DatasetError:
        raise
    except OSError as e:
        raise DatasetError(f"cannot read label file {path}: {e.strerror or e}") from None
    except ValueError as e:  # cut short inside its header, a damaged header
        raise DatasetError(f"cannot read label file {path}: {str(e).splitlines()[0] if str(e) else 'bad header'}") \
            from None
    if not dtype.hasobject and size - data_start < math.prod(shape) * dtype.itemsize:
        raise DatasetError(f"cannot read label file {path}: truncated, {size - data_start} bytes of data where its "
                           f"header's {dtype} {shape} needs {math.prod(shape) * dtype.itemsize}")
    return shape, dtype


def _read_label(path: Path, image_path: Path, image_shape) -> np.ndarray:
    """The .npy's ids in the file's own dtype (range-checked by the caller before any cast: no wraparound); the
    header (shape, dtype, length) is checked before the data is read."""
    shape, dtype = _npy_header(path)
    if len(shape) != 2 or not (np.issubdtype(dtype, np.integer) or dtype == bool):
        raise DatasetError(f"{path}: a label map must be a 2-D integer array, got {dtype} {shape}")
    if tuple(shape) != tuple(image_shape):
        raise _size_mismatch(image_path, image_shape, path, shape)
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:  # changed since its header was read
        raise DatasetError(f"cannot read label file {path}: {getattr(e, 'strerror', None) or e}") from None


VOID_COLOUR = IGNORE_COLOUR  # VOC's name for it


def _read_label_png(path: Path, num_classes: int) -> np.ndarray:
    """A VOC colour-map PNG -> int32 ids; a colour outside the first `num_classes` palette entries is refused."""
    raw, problem = decode_image(read_bytes(path, "label file"), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot read label file {path}: {problem}")
    if raw.dtype != np.uint8:
        bits = 8 * raw.dtype.itemsize
        raise DatasetError(f"{path}: a {bits}-bit PNG; label PNGs are 8-bit VOC colour-map images (class ids as "
                           f"numbers go in SegmentationClass/{path.stem}.npy)")
    if raw.ndim == 2:
        raw = raw[:, :, None].repeat(3, axis=2)
    bgr = raw[:, :, :3]
    rgb = bgr[:, :, ::-1].astype(np.int32)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    palette = voc_colormap(num_classes).astype(np.int32)
    keys = np.concatenate([(palette[:, 0] << 16) | (palette[:, 1] << 8) | palette[:, 2],
                           [(VOID_COLOUR[0] << 16) | (VOID_COLOUR[1] << 8) | VOID_COLOUR[2]]])
    ids = np.concatenate([np.arange(num_classes), [-1]])
    order = np.argsort(keys)
    pos = np.clip(np.searchsorted(keys[order], code), 0, len(keys) - 1)
    found = keys[order][pos] == code
    if not found.all():
        y, x = np.argwhere(~found)[0]
        colour = tuple(int(v) for v in rgb[y, x])
        full = voc_colormap(256).astype(np.int32)
        voc_id = np.flatnonzero((full == np.array(colour)).all(1))
        if voc_id.size:
            raise DatasetError(f"{path}: colour {colour} at ({x}, {y}) is class id {int(voc_id[0])} of the VOC colour "
                               f"map, outside class_names.txt (0..{num_classes - 1}) and not the ignore colour "
                               f"{tuple(VOID_COLOUR)}")
        grey = colour[0] == colour[1] == colour[2] and colour[0] < num_classes
        raise DatasetError(f"{path}: colour {colour} at ({x}, {y}) is not a class of class_names.txt "
                           f"in the VOC colour map: label ids outside class_names.txt"
                           + (" (class ids as grey levels? label PNGs hold VOC colour-map colours)" if grey else ""))
    return ids[order][pos].astype(np.int32)


def _check_ids(label: np.ndarray, label_path: Path, num_classes: int) -> np.ndarray:
    if label.dtype == bool:
        label = label.astype(np.int32)
    bad = (label < -1) | (label >= num_classes)  # in the file's own dtype: int64 2**32 + 3 is not 3
    if bad.any():
        ids = np.unique(label[bad])[:5].tolist()
        y, x = np.argwhere(bad)[0]
        hint = " (255 is VOC's ignore index; here the ignore id is -1)" if 255 in ids else ""
        raise DatasetError(
            f"{label_path}: label ids {ids} are outside class_names.txt (-1..{num_classes - 1}), the first at "
            f"({x}, {y}): ids 0..{num_classes - 1} are the classes, -1 is ignore{hint}"
        )
    return label.astype(np.int32)


def load_split(data_dir, split: str, num_classes: int | None = None) -> Split:
    """Read and check every sample of `split`; `num_classes` defaults to the count in class_names.txt."""
    data_dir = Path(data_dir)
    if num_classes is None:
        num_classes = len(read_class_names(data_dir))
    image_dir = data_dir / split / "JPEGImages"
    label_dir = data_dir / split / "SegmentationClass"
    png_dir = data_dir / split / "SegmentationClassPNG"
    if not image_dir.is_dir():
        raise DatasetError(f"split {split!r} is missing: no directory {image_dir}")
    try:
        paths = sorted(p for p in image_dir.iterdir()
                       if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))  # ._x.jpg of macOS
    except OSError as e:
        raise DatasetError(f"cannot list {image_dir}: {e.strerror or e}") from None
    if not paths:
        raise DatasetError(f"split {split!r} is empty: no images in {image_dir}")
    stems: dict[str, Path] = {}
    for path in paths:
        if path.stem in stems:
            raise DatasetError(f"{image_dir}: two images of one sample, {stems[path.stem].name} and {path.name} "
                               f"(both would take label {path.stem}): keep one")
        stems[path.stem] = path
    for folder, suffix in ((label_dir, ".npy"), (png_dir, ".png")):
        if folder.is_dir():
            try:
                orphans = sorted(p for p in folder.iterdir() if p.suffix.lower() == suffix
                                 and not p.name.startswith(".") and p.stem not in stems)
            except OSError as e:
                raise DatasetError(f"cannot list {folder}: {e.strerror or e}") from None
            if orphans:
                raise DatasetError(f"{orphans[0]}: a label without its image (no {orphans[0].stem}.jpg, .jpeg or "
                                   f".png in {image_dir}; {len(orphans)} such label(s))")
    images, labels = [], []
    for path in paths:
        label_path = label_dir / f"{path.stem}.npy"
        png_path = png_dir / f"{path.stem}.png"
        if not label_path.is_file() and not png_path.is_file():
            raise DatasetError(f"missing label file {label_path} for image {path.name}")
        image = _read_image(path)
        if label_path.is_file():
            label = _read_label(label_path, path, image.shape[:2])
        else:
            label_path, label = png_path, _read_label_png(png_path, num_classes)
            if image.shape[:2] != label.shape:
                raise _size_mismatch(path, image.shape[:2], label_path, label.shape)
        images.append(image)
        labels.append(_check_ids(label, label_path, num_classes))
    return Split(split, tuple(images), tuple(labels), tuple(p.stem for p in paths))


def check_resolution(resolution: int) -> None:
    """The project's rule (vitjax.resolution), raised as a DatasetError like every other data problem."""
    _check_resolution(resolution, error=DatasetError)
