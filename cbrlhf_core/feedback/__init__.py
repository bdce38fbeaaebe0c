from cbrlhf_core.feedback.base import EQUAL, FeedbackSource, Label
from cbrlhf_core.feedback.oracle import SyntheticOracle

__all__ = ["EQUAL", "FeedbackSource", "Label", "SyntheticOracle"]
