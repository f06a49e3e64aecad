"""Arrow schema of the data files: what `datasets` writes for LeRobot's HF features, and the conversion
of per-frame numpy values to and from Arrow columns.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np
import pyarrow as pa

from bindgen.dataset.format import DatasetError
from bindgen.errors import ShapeError

# --------------------------------------------------------------------------------------------
# Arrow schema (what `datasets` writes for LeRobot's HF features)
# --------------------------------------------------------------------------------------------

_IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _arrow_type(ft: Mapping) -> pa.DataType:
    if ft["dtype"] == "image":
        return _IMAGE_STRUCT
    value = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return value
    if len(shape) == 1:
        return pa.list_(value, shape[0])  # datasets.Sequence(length=n)
    out = value
    for _ in shape:  # datasets.ArrayXD storage: nested variable-size lists
        out = pa.list_(out)
    return out


def _hf_feature(ft: Mapping) -> dict:
    """The `datasets.Features` JSON of one LeRobot feature (`get_hf_features_from_features`)."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    shape = list(ft["shape"])
    if shape == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
    if len(shape) > 5:
        raise ShapeError(f"feature shape {shape} has more than 5 dims; datasets supports Array2D..Array5D")
    return {"shape": shape, "dtype": ft["dtype"], "_type": f"Array{len(shape)}D"}


def data_schema(features: Mapping[str, Mapping]) -> pa.Schema:
    """Arrow schema of the data files, with the `huggingface` features metadata."""
    fields = [pa.field(k, _arrow_type(ft)) for k, ft in features.items()]
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in features.items()}}}
    return pa.schema(fields, metadata={b"huggingface": json.dumps(hf).encode()})


def _column(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    """Arrow array of per-frame values (T, *shape) for a numeric feature type."""
    if pa.types.is_fixed_size_list(typ):
        flat = np.ascontiguousarray(values).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)
    if pa.types.is_list(typ):
        arr = np.ascontiguousarray(values)
        out = pa.array(arr.reshape(-1))
        for d in range(arr.ndim - 1, 0, -1):
            n = int(np.prod(arr.shape[:d]))
            offsets = pa.array(np.arange(n + 1, dtype=np.int32) * arr.shape[d], type=pa.int32())
            out = pa.ListArray.from_arrays(offsets, out)
        return out.cast(typ)
    return pa.array(np.ascontiguousarray(values).reshape(-1), type=typ)


def _to_numpy(col: pa.ChunkedArray | pa.Array, ft: Mapping) -> np.ndarray:
    """Inverse of `_column`: arrow column -> (N, *shape) numpy array of the feature dtype."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ExtensionArray):
        arr = arr.storage
    n = len(arr)
    shape = list(ft["shape"])
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    if arr.null_count:
        raise DatasetError(f"feature with shape {shape} has null values")
    out = arr.to_numpy(zero_copy_only=False).astype(ft["dtype"], copy=False)
    want = n * int(np.prod(shape))
    if out.size != want:
        raise DatasetError(f"feature with shape {shape} has {out.size} values for {n} rows, expected {want}")
    return out.reshape([n] + ([] if shape == [1] else shape))
