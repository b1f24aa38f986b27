"""What a trained mixture does: the evaluation protocol (returns, success) and the diversity measures."""
