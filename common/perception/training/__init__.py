"""Training BEVFormer from random initialisation: the ground truth a sample carries, the Hungarian
assignment, the losses, the optimiser's schedule, augmentation, training checkpoints and the loop.

It sits beside the model it trains and reads like the official head's ``loss_single`` /
``get_targets`` (fundamentalvision/BEVFormer), one step per function; ``tests/reference/`` holds the
literal port it is checked against. The nodes never import it: inference needs none of it.

Use: ``common.perception.training.loop.train(model, data, config, out)`` with ``data`` any
:class:`~common.perception.training.data.TrainData` (``common.datasets.targets.NuScenesTrainData``
reads a nuScenes dataroot), or ``bevsplit train`` on the command line.
"""
