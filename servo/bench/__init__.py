"""The benchmarks (``endoservo bench ...``): each prints its figures beside a fixed reference
work timed in the same run. No production module imports from here."""
