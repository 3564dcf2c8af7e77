"""Helpers the tests share: generated images and datasets (not tests themselves)."""
