"""Camera images: JPEG and PNG bytes to and from ``(H, W, 3)`` uint8 RGB arrays.

OpenCV works in BGR; every function here takes and returns RGB, so callers never see the swap.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError


def encode_jpeg(img: NDArray[np.uint8], quality: int = 90) -> bytes:
    """JPEG bytes of an ``(H, W, 3)`` uint8 RGB image (baseline, deterministic).

    Examples
    --------
    >>> data = encode_jpeg(np.zeros((8, 8, 3), np.uint8))
    >>> data[:2], decode_image(data).shape
    (b'\\xff\\xd8', (8, 8, 3))
    """
    return _encode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])


def encode_png(img: NDArray[np.uint8]) -> bytes:
    """Lossless PNG bytes of an ``(H, W, 3)`` uint8 RGB image.

    Examples
    --------
    >>> img = np.arange(48, dtype=np.uint8).reshape(4, 4, 3)
    >>> bool((decode_image(encode_png(img)) == img).all())
    True
    """
    return _encode(".png", img, [])


def decode_image(data: bytes) -> NDArray[np.uint8]:
    """Decode JPEG/PNG bytes into an ``(H, W, 3)`` uint8 **RGB** image (grey images become 3 channels).

    Raises :class:`ValueError` when the bytes are not a decodable image.
    """
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes)")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def read_image(path: str | PathLike[str], *, record: str | None = None) -> NDArray[np.uint8]:
    """The ``(H, W, 3)`` uint8 RGB image of a stored JPEG/PNG file (every camera format a dataset
    stores: nuScenes, NAVSIM, AV2 and Bench2Drive JPEGs, MCAP and synthetic JPEG/PNG).

    Raises :class:`InputError` naming the file (and ``record``, the sample) when it is missing or
    not a decodable image.
    """
    try:
        return decode_image(Path(path).read_bytes())
    except OSError as exc:
        raise InputError(
            path, None, "a readable JPEG/PNG camera image", record=record, got=f"{type(exc).__name__}: {exc.strerror}"
        ) from None
    except ValueError as exc:
        raise InputError(path, None, "a JPEG or PNG image", record=record, got=str(exc)) from None


def _encode(ext: str, img: NDArray[np.uint8], params: list[int]) -> bytes:
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {arr.shape} {arr.dtype}")
    ok, buf = cv2.imencode(ext, cv2.cvtColor(arr, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode the image as {ext}")
    return buf.tobytes()


def check_jpeg_whole(path: Path, record: str) -> None:
    """Raise :class:`InputError` unless ``path`` starts and ends with the JPEG markers (a cheap truncation check)."""
    with open(path, "rb") as fh:
        head = fh.read(2)
        fh.seek(max(path.stat().st_size - 2, 0))
        tail = fh.read(2)
    if head != b"\xff\xd8" or tail != b"\xff\xd9":
        raise InputError(
            path,
            None,
            "a whole JPEG file (start and end markers)",
            record=record,
            got=f"first bytes {head.hex()}, last bytes {tail.hex()}",
        )
