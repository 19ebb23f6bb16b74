"""Thin Click commands of clad-train / clad-eval / clad-plan."""
