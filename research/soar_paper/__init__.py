"""The paper's full network (SOAR, CVPR 2026): a research route for GPU machines.

Training, export and evaluation of the network, with its own command group (`soar paper ...`)
and its own dependencies (`pip install 'soar[paper]'`: torch, onnx). The served route (cell maps)
never imports this package; a map package of the network is refused by ``soar.mappkg`` with a
message that points here.
"""
