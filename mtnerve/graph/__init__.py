"""Batched graphs of mixed bodies: the step between the morphology graphs and the policies."""

from mtnerve.graph.batch import GRAPH_KINDS, BodyGraph, GraphBatch, GraphBatchCache, star_edge_types

__all__ = ["GRAPH_KINDS", "BodyGraph", "GraphBatch", "GraphBatchCache", "star_edge_types"]
