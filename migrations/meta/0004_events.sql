-- job events and webhooks (#15).
-- every job change, in order: what SSE streams read and what Last-Event-ID resumes from. The log is
-- bounded (--event-log-size): the oldest rows are trimmed, and autoincrement keeps ids rising
-- across trims and restarts, so an id never means two events.
create table job_event (
    id         integer primary key autoincrement,
    job_id     text not null,
    tenant     text not null,
    job_type   text not null,
    kind       text not null check (kind in ('progress', 'status', 'result')),
    status     text not null,
    data       text not null,   -- json: the job (status, result) or {id, type, status, progress}
    created_at text not null
);
create index job_event_job on job_event(job_id, id);
create index job_event_tenant on job_event(tenant, id);

-- the callback a job was posted with, json {"url","secret","events"}, and what its delivery did.
alter table job add column callback text;
alter table job add column callback_attempts integer not null default 0;
alter table job add column callback_last_status integer;
alter table job add column callback_last_error text;
alter table job add column callback_delivered_at text;

-- the webhook outbox: one row per delivery, written in the transaction that makes the job terminal,
-- so a crash can lose neither. No foreign key: deleting the job does not cancel its delivery.
create table callback_outbox (
    id              text primary key,   -- sent as X-Pointd-Delivery on every attempt
    job_id          text not null,
    tenant          text not null,
    url             text not null,
    secret          text,
    event           text not null,      -- the job status that triggered it
    body            text not null,      -- the exact bytes every attempt posts (and signs)
    attempts        integer not null default 0,
    created_ms      integer not null,   -- unix ms; retries stop 24 h after it
    next_attempt_ms integer not null,
    last_status     integer,
    last_error      text,
    delivered_at    text,
    gave_up_at      text
);
create index callback_outbox_due on callback_outbox(next_attempt_ms)
    where delivered_at is null and gave_up_at is null;
