"""Training BEVFormer from random initialisation: the ground truth a sample carries, the Hungarian
assignment, the losses, the optimiser's schedule, augmentation, training checkpoints and the loop.

It sits beside the model it trains and reads like the official head's ``loss_single`` /
``get_targets`` (fundamentalvision/BEVFormer), one step per function; ``tests/reference/`` holds the
literal port it is checked against. The nodes never import it: inference needs none of it.

From Python::

    from common.datasets.nuscenes import NuScenesSource
    from common.datasets.targets import NuScenesTrainData
    from common.perception.training.loop import TrainConfig, Trainer, init_model, train

    model = init_model("micro", seed=0)
    data = NuScenesTrainData(NuScenesSource(DATAROOT, config=model.config, split="world_train"))
    trainer = train(Trainer(model, data, TrainConfig(steps=2000)), "micro.pth")

``data`` may be any :class:`~common.perception.training.data.TrainData`; on the command line the
same is ``bevsplit train --model micro --data DATAROOT --split world_train --out micro.pth``.
"""
