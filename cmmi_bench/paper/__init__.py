"""The paper's tables: published rows typed in from the paper, and measured rows from eval runs."""
