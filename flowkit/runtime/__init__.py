"""The runtime: everything ``flowkit.Estimator().predict`` runs, and nothing else.

It imports numpy, onnxruntime and pykdtree (scipy only where a step asks for it: ego-motion
estimation) and no other part of flowkit, so an embedder can read it in one sitting and vendor
it alone. The order a pair goes through:

- ``estimator``: checks the inputs, then runs the steps below and returns a ``Prediction``;
- ``egomotion``: estimates the sensor's motion when the caller has no poses;
- ``ground``: marks the ground, which the model never sees;
- ``preprocess``: the pillar grid and the network's input tensors (shared with training);
- ``session``: the one place an onnxruntime session is opened;
- ``gate`` and ``refine``: the steps after the network (zero unsupported motion, fit rigid motions
  to moving clusters);
- ``stream``: the same model on a stream, each sweep encoded once;
- ``model_meta``: the metadata that makes an ONNX file self-describing (``ModelMeta``);
- ``geometry`` and ``paths``: array checks and rigid transforms; where the default model is.
"""
