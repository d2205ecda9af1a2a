"""Fast map building: a shared, scene-agnostic encoder and a per-map head trained on cached features.

The encoder is SoarNet up to the regression head's input (``SoarNet.encode(...)[-1]``),
pretrained once on generated scenes (``soar encoder train``) and shipped in
``soar/assets/encoder``. A map then only trains the head on a buffer of encoder features of
its training frames (the ACE protocol); ``assemble`` joins the two into an ordinary SoarNet
checkpoint, so export, calibration, evaluation and serving see nothing new.
"""
