"""TorchRL transforms of torchrl-stitch (installed as ``torchrl_stitch.transforms``).

The encoder and stitcher transforms arrive with the perception and stitching work.
"""

__all__: list[str] = []
