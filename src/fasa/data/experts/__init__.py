"""Scripted experts that read a simulator's privileged state (object poses, goal predicates) to make demonstrations."""
