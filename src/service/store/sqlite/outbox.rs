//! The webhook outbox in SQLite (the table `webhook_outbox`; see `store::Outbox`).

use std::time::Duration;

use rusqlite::{params, OptionalExtension};
use serde_json::Value;

use super::{append, SqliteStore};
use crate::service::store::rows::event_record;
use crate::service::store::{
    now_ms, Claimed, Delivery, EventKind, Outbox, StoreError, OLDEST_OF_ITS_JOB,
};

impl Outbox for SqliteStore {
    fn claim_deliveries(
        &self,
        owner: &str,
        lease: Duration,
        limit: usize,
    ) -> Result<Claimed, StoreError> {
        let now = now_ms();
        let until = now + lease.as_millis() as i64;
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let claimed: Vec<(i64, String, u32)> = {
            let mut stmt = tx.prepare(&format!(
                "UPDATE webhook_outbox SET lease_owner = ?1, lease_until_ms = ?2 \
                 WHERE event_id IN (SELECT o.event_id FROM webhook_outbox o \
                     WHERE o.due_ms <= ?3 AND o.lease_until_ms <= ?3 AND {OLDEST_OF_ITS_JOB} \
                     ORDER BY o.due_ms LIMIT ?4) \
                 RETURNING event_id, url, attempts"
            ))?;
            let rows = stmt.query_map(params![owner, until, now, limit as i64], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })?;
            rows.collect::<Result<_, _>>()?
        };
        let mut deliveries = Vec::with_capacity(claimed.len());
        for (event_id, url, attempts) in claimed {
            let event = tx
                .query_row(
                    "SELECT job_id, kind, data, created_ms FROM events WHERE id = ?1",
                    [event_id],
                    |r| {
                        let (job, kind, data, created): (String, String, String, i64) =
                            (r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?);
                        Ok(event_record(event_id, job, &kind, &data, created))
                    },
                )
                .optional()?;
            match event {
                Some(event) => deliveries.push(Delivery {
                    event,
                    url,
                    attempts,
                }),
                // Its job was deleted between the two statements: nothing left to deliver.
                None => {
                    tx.execute("DELETE FROM webhook_outbox WHERE event_id = ?1", [event_id])?;
                }
            }
        }
        let next_due_ms: Option<i64> = tx.query_row(
            &format!(
                "SELECT MIN(o.due_ms) FROM webhook_outbox o \
                 WHERE o.lease_until_ms <= ?1 AND {OLDEST_OF_ITS_JOB}"
            ),
            [now],
            |r| r.get(0),
        )?;
        tx.commit()?;
        Ok(Claimed {
            deliveries,
            next_due_ms,
        })
    }

    fn finish_delivery(
        &self,
        delivery: &Delivery,
        owner: &str,
        record: Value,
        retry_at_ms: Option<i64>,
    ) -> Result<(), StoreError> {
        let (job, event_id) = (&delivery.event.job_id, delivery.event.id);
        let now = now_ms();
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let exists = tx
            .query_row("SELECT 1 FROM jobs WHERE id = ?1", [job], |_| Ok(()))
            .optional()?
            .is_some();
        let ev = if exists {
            Some(append(&tx, job, EventKind::Webhook, record, now)?)
        } else {
            None
        };
        match retry_at_ms {
            // Only while this server still holds it: after its lease ran out, another may.
            Some(due) => tx.execute(
                "UPDATE webhook_outbox SET attempts = attempts + 1, due_ms = ?2, \
                     lease_owner = NULL, lease_until_ms = 0 \
                 WHERE event_id = ?1 AND lease_owner = ?3",
                params![event_id, due, owner],
            )?,
            None => tx.execute("DELETE FROM webhook_outbox WHERE event_id = ?1", [event_id])?,
        };
        tx.commit()?;
        drop(conn);
        self.notify(ev);
        Ok(())
    }

    fn release_deliveries(&self, owner: &str) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE webhook_outbox SET lease_owner = NULL, lease_until_ms = 0 WHERE lease_owner = ?1",
            [owner],
        )?;
        Ok(())
    }
}
