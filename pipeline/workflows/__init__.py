"""Commands that run other stages: `ecd quickstart` (quickstart, its report in quickstart_report) and
`ecd reproduce` (reproduce); the cost model of both (costs)."""
