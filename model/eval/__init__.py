"""Evaluation: Recall@N and Recall@1% over run pairs, the evaluation of a trained run, and its pictures."""
