"""Adaptation: profiles, the latency model (Equation 4), optPar (Algorithm 5), bandwidth estimators, traces and the trace-based evaluation. Sans-IO."""
