"""dreamfill: bucket-filling controllers for wheel loaders, trained inside a learned world model."""

__version__ = "0.1.0"
