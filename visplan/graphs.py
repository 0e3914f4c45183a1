"""Shortest paths on small undirected graphs (visibility and Voronoi graphs of the planners)."""

from __future__ import annotations

import heapq

import numpy as np


def _dijkstra(n_nodes: int, edges: np.ndarray, lengths: np.ndarray, source: int, target: int | None):
    neighbours: list[list[tuple[int, float]]] = [[] for _ in range(n_nodes)]
    for (a, b), w in zip(np.asarray(edges, dtype=int).reshape(-1, 2).tolist(), np.asarray(lengths, dtype=float).tolist()):
        neighbours[a].append((b, w))
        neighbours[b].append((a, w))
    dist = np.full(n_nodes, np.inf)
    parent = np.full(n_nodes, -1)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == target:
            break
        if d > dist[u]:
            continue
        for v, w in neighbours[u]:
            if d + w < dist[v]:
                dist[v] = d + w
                parent[v] = u
                heapq.heappush(heap, (d + w, v))
    return dist, parent


def shortest_path(n_nodes: int, edges: np.ndarray, lengths: np.ndarray, source: int, target: int) -> list[int] | None:
    """Node sequence of a shortest path from ``source`` to ``target`` over undirected ``edges``
    ``(E, 2)`` of ``lengths`` ``(E,)``; ``None`` when they are not connected."""
    dist, parent = _dijkstra(n_nodes, edges, lengths, source, target)
    if not np.isfinite(dist[target]):
        return None
    route = [target]
    while route[-1] != source:
        route.append(int(parent[route[-1]]))
    return route[::-1]


def distances(n_nodes: int, edges: np.ndarray, lengths: np.ndarray, source: int) -> np.ndarray:
    """Shortest distances ``(n_nodes,)`` from ``source`` (``inf`` where unreachable)."""
    return _dijkstra(n_nodes, edges, lengths, source, None)[0]
