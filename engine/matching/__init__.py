"""Pairwise matchers. Each returns a :class:`engine.matching.result.PairResult` for a pair of prepared scans."""
