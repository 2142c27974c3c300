"""Training toolchain (needs ``pip install "flowkit[train]"``: torch, onnx, scipy, tqdm).

Nothing here is imported by the runtime package; ``import flowkit`` never
imports torch. The core pieces: ``student`` (FastFlow3D in torch, built from a
config dataclass) and ``export`` (one self-describing ONNX file per model,
checked against onnxruntime on a real pair before it is written).
"""

try:
    import torch  # noqa: F401
except ModuleNotFoundError as _exc:  # name what to install, not only the module
    raise ImportError("flowkit.train needs torch: pip install torch==2.13.0 (the CPU build), then "
                      "pip install 'flowkit[train]'") from _exc
