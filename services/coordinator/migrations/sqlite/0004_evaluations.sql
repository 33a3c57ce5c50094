-- The evaluation of a job's final checkpoint. SQLite flavour;
-- postgres/0004_evaluations.sql is the same schema.
--
-- What to evaluate (JobSpec.evaluation) is part of the spec and is stored with it in
-- jobs.spec_json, like every other spec field, so the spec has one copy; this table holds
-- what rank 0 reports. One row per job, replaced by each report: a restarted job's newer run
-- evaluates again and its report wins. `suites_json` holds the per-suite success and grasp
-- rates (successes, episodes, rate and Wilson interval) in the spec's order, then "all".
CREATE TABLE job_evaluations (
    job_id          BIGINT NOT NULL,
    run_id          BIGINT NOT NULL,
    state           TEXT   NOT NULL,
    message         TEXT   NOT NULL,
    checkpoint_step BIGINT NOT NULL,
    checkpoint_uri  TEXT   NOT NULL,
    suites_json     TEXT   NOT NULL,
    started_ms      BIGINT NOT NULL,
    finished_ms     BIGINT NOT NULL,
    PRIMARY KEY (job_id)
) WITHOUT ROWID;
