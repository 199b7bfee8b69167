"""magman-drake: trajectory planning and tracking for the MagMan platform, on Drake."""

__version__ = "0.1.0"
