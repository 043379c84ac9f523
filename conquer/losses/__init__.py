"""Losses: Hungarian matching (its own costs), the terms of a head, the weight table, and the one
assembly (SetCriterion)."""
