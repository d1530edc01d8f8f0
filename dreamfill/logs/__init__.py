"""Recorded logs, their validation and import, and automatic labelling of bucket fillings."""
