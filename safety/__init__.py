"""safety: the bounded avoidance law (16)-(18) and its parameter design (Section 4.3, App. C)."""
