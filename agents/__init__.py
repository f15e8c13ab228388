"""agents: the analytic tracking law (10) and, later, learned policies."""
