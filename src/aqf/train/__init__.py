"""Training stages: the tiny vision tower's dense pretraining (``pretrain_vision``), the backbone's
vision-language pretraining (``pretrain_backbone``; the vision stage is its phase 1 when
``train.vision.steps`` > 0) and the joint language-action training of a policy (``train_policy``)."""
