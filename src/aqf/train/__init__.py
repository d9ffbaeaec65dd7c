"""Training stages: the backbone's vision-language pretraining (and, later, the policy)."""
