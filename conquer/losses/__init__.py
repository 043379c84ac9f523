"""Losses: Hungarian matching, detection losses (focal, box, GIoU), query contrast."""
