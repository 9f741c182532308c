"""Exported models for deployment: ONNX graphs of the learned stages, checked with ``onnx.checker``, compared with
torch in ONNX Runtime, and run by the nodes with ``backend:=onnxruntime``.

* ``onnx_graph``: one graph (export, check, session, parity, latency) and :class:`OrtGraph`, a graph called like
  the torch module it replaces;
* ``graphs``: which graphs each model is cut into (the pieces its runner calls);
* ``bundle``: ``genie4d export``'s folder (graphs + ``manifest.json`` + ``parity.json``) and its loading.
"""
