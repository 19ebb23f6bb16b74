"""Encoders that compute features: ``visual`` (frames and clips) and ``text`` (descriptions)."""
