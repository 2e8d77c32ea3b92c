"""The rule kit: rule interface (api), map indexing, context building, rule files, execution."""
