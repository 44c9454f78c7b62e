"""Traversability models shared by perception (inference) and the learner (training): the TravNet
network (travnet, on resnet), its checkpoints with their model cards (checkpoint), the geometric and
blind baselines (geometric), all of them behind one Model interface with the shipped default in
weights/ (models), and TravNet served through ONNX Runtime or TensorRT (runtime)."""
