"""The scoring side: eq. (2) errors per test split, the long error table, ranks
and rank correlation, the paper's findings, figures and the HTML report."""
