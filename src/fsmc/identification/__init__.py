"""Identification from records: reading recorded runs (`records`) and fitting plant
parameters to them (`identify`). Sits on the model and the rollout; studies and the app use it."""
