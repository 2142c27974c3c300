"""Training toolchain (needs ``pip install "flowkit[train]"``: torch, onnx, scipy, tqdm).

Nothing here is imported by the runtime package; ``import flowkit`` never
imports torch. The core pieces: ``student`` (FastFlow3D in torch, built from a
config dataclass) and ``export_onnx`` (one self-describing ONNX file per model,
checked against onnxruntime on a real pair before it is written).
"""
