from cbrlhf_core.feedback.base import EQUAL, AsyncFeedbackSource, FeedbackSource, Label
from cbrlhf_core.feedback.oracle import SyntheticOracle

__all__ = ["EQUAL", "AsyncFeedbackSource", "FeedbackSource", "Label", "SyntheticOracle"]
