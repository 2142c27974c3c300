"""Training toolchain (needs ``pip install flowkit[train]``: torch, onnx).

Nothing here is imported by the runtime package; ``import flowkit`` never
imports torch. Modules: ``student`` (FastFlow3D in torch), ``export_onnx``
(one self-describing ONNX file per model, with a torch/onnxruntime parity check).
"""
