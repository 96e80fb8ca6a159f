"""The wire protocol of ``fvkv serve`` (docs/serve.md): JSON control messages, binary frames and results.

A binary message is ``b"FVKV"``, a little-endian uint32 header length, a UTF-8 JSON header and a payload whose
layout the header gives. Nothing a client sends is ever unpickled or opened as a path: images are decoded by
PIL from bytes (JPEG and PNG only, checked by their signature), raw frames are read as float32 or uint8 arrays of
the shape the header states. Each function here raises :class:`ProtocolError` (a code and a message, answered to
that session alone) for a malformed message.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

from fvkv._validate import integer

MAGIC = b"FVKV"
_HEAD = struct.Struct("<4sI")
#: Largest JSON header accepted in a binary message (bytes).
MAX_HEADER_BYTES = 64 * 1024
#: Image signatures accepted as encoded frames.
IMAGE_SIGNATURES = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
#: Raw frame dtypes accepted (uint8 is 0-255, divided by 255 on arrival).
RAW_DTYPES = {"float32": np.float32, "uint8": np.uint8}
#: How depth and confidence maps travel: zlib-compressed float16 (default), float32 (lossless) or 16-bit PNG.
DEPTH_ENCODINGS = ("f16", "f32", "png16")
#: Version of this protocol, sent in the server's ``ready`` message.
PROTOCOL_VERSION = 1


class ProtocolError(ValueError):
    """A malformed message: ``code`` (a short word, e.g. ``"bad_header"``) and a message for the client."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def pack(header: dict, payload: bytes = b"") -> bytes:
    """A binary message: ``header`` (JSON-serialisable) then ``payload``."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return _HEAD.pack(MAGIC, len(head)) + head + payload


def unpack(message: bytes) -> tuple[dict, memoryview]:
    """``(header, payload)`` of a binary message; :class:`ProtocolError` if it is not one."""
    view = memoryview(message)
    if len(view) < _HEAD.size:
        raise ProtocolError("bad_header", f"binary message of {len(view)} bytes is shorter than its 8-byte prefix")
    magic, size = _HEAD.unpack_from(view)
    if magic != MAGIC:
        raise ProtocolError("bad_header", "binary message does not start with b'FVKV'")
    if size > MAX_HEADER_BYTES or _HEAD.size + size > len(view):
        raise ProtocolError("bad_header", f"header length {size} does not fit the message ({len(view)} bytes)")
    try:
        header = json.loads(bytes(view[_HEAD.size : _HEAD.size + size]))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError("bad_header", f"header is not JSON: {err}") from None
    if not isinstance(header, dict):
        raise ProtocolError("bad_header", f"header must be a JSON object, got {type(header).__name__}")
    return header, view[_HEAD.size + size :]


def parse_control(text: str) -> dict:
    """A JSON text message as a dict with a string ``type``; :class:`ProtocolError` otherwise."""
    try:
        message = json.loads(text)
    except json.JSONDecodeError as err:
        raise ProtocolError("bad_json", f"text message is not JSON: {err}") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError("bad_json", 'a text message must be a JSON object with a string "type"')
    return message


# ---------------------------------------------------------------------------------------------- frames
def encode_frame(frame, seq: int) -> bytes:
    """A frame message: ``frame`` is JPEG/PNG bytes, or an array/tensor [3, H, W] (float32 in [0, 1] or uint8)."""
    if isinstance(frame, (bytes, bytearray, memoryview)):
        data = bytes(frame)
        kind = next((k for k, sig in IMAGE_SIGNATURES.items() if data.startswith(sig)), None)
        if kind is None:
            raise ValueError("frame bytes must be a JPEG or PNG image (raw pixels go as an array [3, H, W])")
        return pack({"seq": seq, "format": kind}, data)
    if hasattr(frame, "detach"):  # a torch tensor
        frame = frame.detach().cpu().numpy()
    array = np.ascontiguousarray(frame)
    if array.dtype == np.float64:
        array = array.astype(np.float32)
    name = next((n for n, t in RAW_DTYPES.items() if array.dtype == t), None)
    if name is None or array.ndim != 3 or array.shape[0] != 3:
        raise ValueError(f"frame must be [3, H, W] float32 or uint8, got {array.dtype} {list(array.shape)}")
    return pack({"seq": seq, "format": "raw", "dtype": name, "shape": list(array.shape)}, array.tobytes())


def _int(header: dict, key: str) -> int:
    value = header.get(key)
    try:
        return integer(f"header field {key!r}", value, minimum=0)
    except (TypeError, ValueError) as err:
        raise ProtocolError("bad_header", str(err)) from None


def decode_frame(header: dict, payload: memoryview, max_pixels: int) -> np.ndarray:
    """A frame message's image as float32 [3, H, W] in [0, 1]; :class:`ProtocolError` for anything malformed.

    ``max_pixels`` bounds H * W before anything is decoded (a small JPEG may claim a huge size).
    """
    kind = header.get("format")
    if kind == "raw":
        dtype = RAW_DTYPES.get(header.get("dtype"))
        shape = header.get("shape")
        if dtype is None:
            raise ProtocolError("bad_frame", f"raw frame dtype must be one of {sorted(RAW_DTYPES)}")
        if not (isinstance(shape, list) and len(shape) == 3 and shape[0] == 3):
            raise ProtocolError("bad_frame", f"raw frame shape must be [3, H, W], got {shape!r}")
        if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape):
            raise ProtocolError("bad_frame", f"raw frame shape must hold positive ints, got {shape!r}")
        if shape[1] * shape[2] > max_pixels:
            raise ProtocolError("frame_too_large", f"frame of {shape[1]}x{shape[2]} pixels exceeds {max_pixels}")
        want = 3 * shape[1] * shape[2] * np.dtype(dtype).itemsize
        if len(payload) != want:
            raise ProtocolError(
                "bad_frame", f"raw frame {shape} {header['dtype']} needs {want} bytes, got {len(payload)}"
            )
        array = np.frombuffer(payload, dtype=dtype).reshape(shape)
        array = array.astype(np.float32) / 255.0 if dtype == np.uint8 else array.copy()
    elif kind in IMAGE_SIGNATURES:
        array = _decode_image(bytes(payload), kind, max_pixels)
    else:
        raise ProtocolError("bad_frame", f"frame format must be 'jpeg', 'png' or 'raw', got {kind!r}")
    if not np.isfinite(array).all():
        raise ProtocolError("bad_frame", "frame holds NaN or inf")
    low, high = float(array.min()), float(array.max())
    if low < 0.0 or high > 1.0:
        raise ProtocolError("bad_frame", f"frame must be RGB in [0, 1], got values in [{low:g}, {high:g}]")
    return array


def _decode_image(data: bytes, kind: str, max_pixels: int) -> np.ndarray:
    import io

    from PIL import Image, UnidentifiedImageError

    if not data.startswith(IMAGE_SIGNATURES[kind]):
        raise ProtocolError("bad_frame", f"frame says format {kind!r} but its bytes are not a {kind.upper()} image")
    try:
        with Image.open(io.BytesIO(data), formats=[kind.upper()]) as img:
            w, h = img.size
            if w * h > max_pixels:
                raise ProtocolError("frame_too_large", f"image of {w}x{h} pixels exceeds {max_pixels}")
            rgb = np.asarray(img.convert("RGB"), dtype=np.uint8)
    except ProtocolError:
        raise
    except (OSError, UnidentifiedImageError, ValueError, Image.DecompressionBombError) as err:
        raise ProtocolError("bad_frame", f"could not decode the {kind.upper()} image: {err}") from None
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / 255.0


# ---------------------------------------------------------------------------------------------- results
def encode_map(array: np.ndarray, encoding: str) -> tuple[dict, bytes]:
    """A float map [H, W] (or [H, W, C]) as ``(description, bytes)`` in ``encoding`` (see :data:`DEPTH_ENCODINGS`)."""
    array = np.ascontiguousarray(array, dtype=np.float32)
    if encoding == "f32":
        return {"encoding": "f32", "shape": list(array.shape)}, zlib.compress(array.tobytes(), 1)
    if encoding == "f16":
        return {"encoding": "f16", "shape": list(array.shape)}, zlib.compress(array.astype(np.float16).tobytes(), 1)
    if encoding == "png16":
        import io

        from PIL import Image

        if array.ndim != 2:
            raise ValueError("png16 encodes [H, W] maps only")
        low, high = float(array.min()), float(array.max())
        scale = (high - low) / 65535.0 if high > low else 1.0
        levels = np.round((array - low) / scale).clip(0, 65535).astype(np.uint16)
        buffer = io.BytesIO()
        Image.fromarray(levels).save(buffer, format="PNG")
        return {"encoding": "png16", "shape": list(array.shape), "min": low, "scale": scale}, buffer.getvalue()
    raise ValueError(f"encoding must be one of {DEPTH_ENCODINGS}, got {encoding!r}")


def decode_map(desc: dict, data: bytes) -> np.ndarray:
    """The float32 array :func:`encode_map` described by ``desc`` and ``data``."""
    shape = tuple(desc["shape"])
    if desc["encoding"] == "f32":
        return np.frombuffer(zlib.decompress(data), dtype=np.float32).reshape(shape).copy()
    if desc["encoding"] == "f16":
        return np.frombuffer(zlib.decompress(data), dtype=np.float16).reshape(shape).astype(np.float32)
    if desc["encoding"] == "png16":
        import io

        from PIL import Image

        with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
            levels = np.asarray(img, dtype=np.float32)
        return (levels * desc["scale"] + desc["min"]).astype(np.float32).reshape(shape)
    raise ValueError(f"unknown map encoding {desc['encoding']!r}")


def encode_result(header: dict, maps: dict[str, np.ndarray], encoding: str) -> bytes:
    """A result message: ``header`` plus each map of ``maps`` encoded, its place in the payload under its name."""
    parts, offset, header = [], 0, dict(header)
    for name, array in maps.items():
        desc, data = encode_map(array, encoding)
        header[name] = {**desc, "offset": offset, "length": len(data)}
        parts.append(data)
        offset += len(data)
    return pack(header, b"".join(parts))


def decode_result(message: bytes, names: tuple[str, ...]) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, {name: array})`` of a result message (the maps of ``names`` the header describes)."""
    header, payload = unpack(message)
    maps = {}
    for name in names:
        desc = header.get(name)
        if isinstance(desc, dict):
            start = desc["offset"]
            maps[name] = decode_map(desc, bytes(payload[start : start + desc["length"]]))
    return header, maps
