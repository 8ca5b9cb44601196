//! The webhook outbox in PostgreSQL (the table `webhook_outbox`; see `store::Outbox`): every
//! replica's dispatcher claims from it with `FOR UPDATE SKIP LOCKED`, so a delivery is held by
//! one replica at a time and taken up by another when that one's lease runs out.

use std::time::Duration;

use serde_json::Value;

use super::{append, db, PgStore};
use crate::service::store::rows::event_record;
use crate::service::store::{
    now_ms, Claimed, Delivery, EventKind, Outbox, StoreError, OLDEST_OF_ITS_JOB,
};

impl Outbox for PgStore {
    fn claim_deliveries(
        &self,
        owner: &str,
        lease: Duration,
        limit: usize,
    ) -> Result<Claimed, StoreError> {
        let owner = owner.to_string();
        // The replicas' clocks, like the events' times: leases are tens of seconds long.
        let now = now_ms();
        let until = now + lease.as_millis() as i64;
        self.call(move |c| {
            Box::pin(async move {
                let tx = c.transaction().await.map_err(db)?;
                let rows = tx
                    .query(
                        &format!(
                            "UPDATE webhook_outbox SET lease_owner = $1, lease_until_ms = $2
                             WHERE event_id IN (SELECT o.event_id FROM webhook_outbox o
                                 WHERE o.due_ms <= $3 AND o.lease_until_ms <= $3
                                   AND {OLDEST_OF_ITS_JOB}
                                 ORDER BY o.due_ms LIMIT $4 FOR UPDATE SKIP LOCKED)
                             RETURNING event_id, url, attempts"
                        ),
                        &[&owner, &until, &now, &(limit as i64)],
                    )
                    .await
                    .map_err(db)?;
                let ids: Vec<i64> = rows.iter().map(|r| r.get(0)).collect();
                let events = tx
                    .query(
                        "SELECT id, job_id, kind, data, created_ms FROM events WHERE id = ANY($1)",
                        &[&ids],
                    )
                    .await
                    .map_err(db)?;
                let mut deliveries = Vec::with_capacity(rows.len());
                for r in &rows {
                    let id: i64 = r.get(0);
                    let Some(e) = events.iter().find(|e| e.get::<_, i64>(0) == id) else {
                        continue; // its job was deleted meanwhile
                    };
                    let (kind, data): (String, String) = (e.get(2), e.get(3));
                    deliveries.push(Delivery {
                        event: event_record(id, e.get(1), &kind, &data, e.get(4)),
                        url: r.get(1),
                        attempts: r.get::<_, i32>(2) as u32,
                    });
                }
                let next = tx
                    .query_one(
                        &format!(
                            "SELECT MIN(o.due_ms) FROM webhook_outbox o
                             WHERE o.lease_until_ms <= $1 AND {OLDEST_OF_ITS_JOB}"
                        ),
                        &[&now],
                    )
                    .await
                    .map_err(db)?;
                tx.commit().await.map_err(db)?;
                Ok(Claimed {
                    deliveries,
                    next_due_ms: next.get(0),
                })
            })
        })
    }

    fn finish_delivery(
        &self,
        delivery: &Delivery,
        owner: &str,
        record: Value,
        retry_at_ms: Option<i64>,
    ) -> Result<(), StoreError> {
        let (job, event_id) = (delivery.event.job_id.clone(), delivery.event.id);
        let owner = owner.to_string();
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                let exists = tx
                    .query_opt("SELECT 1 FROM jobs WHERE id = $1 FOR UPDATE", &[&job])
                    .await
                    .map_err(db)?
                    .is_some();
                if exists {
                    append(&tx, &job, EventKind::Webhook, record, now).await?;
                }
                match retry_at_ms {
                    // Only while this replica still holds it: after its lease ran out, another
                    // may.
                    Some(due) => {
                        tx.execute(
                            "UPDATE webhook_outbox SET attempts = attempts + 1, due_ms = $2,
                                 lease_owner = NULL, lease_until_ms = 0
                             WHERE event_id = $1 AND lease_owner = $3",
                            &[&event_id, &due, &owner],
                        )
                        .await
                    }
                    None => {
                        tx.execute(
                            "DELETE FROM webhook_outbox WHERE event_id = $1",
                            &[&event_id],
                        )
                        .await
                    }
                }
                .map_err(db)?;
                tx.commit().await.map_err(db)?;
                Ok(())
            })
        })
    }

    fn release_deliveries(&self, owner: &str) -> Result<(), StoreError> {
        let owner = owner.to_string();
        self.call(move |c| {
            Box::pin(async move {
                c.execute(
                    "UPDATE webhook_outbox SET lease_owner = NULL, lease_until_ms = 0
                     WHERE lease_owner = $1",
                    &[&owner],
                )
                .await
                .map_err(db)?;
                Ok(())
            })
        })
    }
}
