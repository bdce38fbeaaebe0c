from cbrlhf_core.models.networks import EnsembleLinear, EnsembleMLP, StateActionModel, mlp

__all__ = ["EnsembleLinear", "EnsembleMLP", "StateActionModel", "mlp"]
