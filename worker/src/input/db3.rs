//! ROS 2 bags in SQLite3 storage (`.db3`, rosbag2's default before Iron): a `topics` table
//! (id, name, type, serialization_format) and a `messages` table (topic_id, timestamp, data).
//!
//! Opened read-only and `immutable=1` (the file is not expected to change, and the shared
//! folder is read-only, so SQLite must not try to create a journal or take locks). Messages
//! come ordered by timestamp (ties by row id, the recording order) straight from a query, so a
//! read holds one row at a time.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rusqlite::{types::ValueRef, Connection, OpenFlags};

use crate::input::bag::BagError;

pub const MAGIC: &[u8] = b"SQLite format 3\0";

#[derive(Debug, Clone)]
pub struct Topic {
    pub id: i64,
    pub name: String,
    pub type_name: String,
    pub serialization_format: String,
}

pub struct Db3 {
    path: PathBuf,
    /// rusqlite connections are not `Sync`; a bag is shared by reference across threads.
    conn: Mutex<Connection>,
    topics: BTreeMap<i64, Topic>,
}

/// `file:` URI of a path, percent-encoding what a URI would read otherwise.
fn uri(path: &Path) -> String {
    let mut out = String::from("file:");
    for b in path.as_os_str().as_encoded_bytes() {
        match *b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'/' | b'-' | b'_' | b'.' | b'~' => {
                out.push(*b as char)
            }
            other => out.push_str(&format!("%{other:02X}")),
        }
    }
    out.push_str("?mode=ro&immutable=1");
    out
}

impl Db3 {
    pub fn open(path: &Path) -> Result<Db3, BagError> {
        let err = |e: rusqlite::Error| BagError::Sqlite {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let abs = std::path::absolute(path).map_err(|source| BagError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let conn = Connection::open_with_flags(
            uri(&abs),
            OpenFlags::SQLITE_OPEN_READ_ONLY
                | OpenFlags::SQLITE_OPEN_URI
                | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(err)?;
        let mut topics = BTreeMap::new();
        {
            let mut st = conn
                .prepare("SELECT id, name, type, serialization_format FROM topics")
                .map_err(err)?;
            let rows = st
                .query_map([], |r| {
                    Ok(Topic {
                        id: r.get(0)?,
                        name: r.get(1)?,
                        type_name: r.get(2)?,
                        serialization_format: r.get(3)?,
                    })
                })
                .map_err(err)?;
            for t in rows {
                let t = t.map_err(err)?;
                topics.insert(t.id, t);
            }
        }
        Ok(Db3 {
            path: path.to_path_buf(),
            conn: Mutex::new(conn),
            topics,
        })
    }

    fn err(&self, e: rusqlite::Error) -> BagError {
        BagError::Sqlite {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding it cannot leave the read-only connection inconsistent.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn topic_named(&self, name: &str) -> Option<&Topic> {
        self.topics.values().find(|t| t.name == name)
    }

    /// Topics with their message counts, merged by name.
    pub fn topics(&self) -> Result<Vec<(Topic, u64)>, BagError> {
        let conn = self.conn();
        let mut st = conn
            .prepare("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id")
            .map_err(|e| self.err(e))?;
        let mut counts: BTreeMap<i64, u64> = BTreeMap::new();
        let rows = st
            .query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)))
            .map_err(|e| self.err(e))?;
        for r in rows {
            let (id, n) = r.map_err(|e| self.err(e))?;
            counts.insert(id, n.max(0) as u64);
        }
        Ok(self
            .topics
            .values()
            .map(|t| (t.clone(), counts.get(&t.id).copied().unwrap_or(0)))
            .collect())
    }

    pub fn time_range(&self) -> Option<(u64, u64)> {
        let conn = self.conn();
        conn.query_row(
            "SELECT MIN(timestamp), MAX(timestamp) FROM messages",
            [],
            |r| Ok((r.get::<_, Option<i64>>(0)?, r.get::<_, Option<i64>>(1)?)),
        )
        .ok()
        .and_then(|(a, b)| Some((a?.max(0) as u64, b?.max(0) as u64)))
    }

    /// Calls `f(topic, log_time, payload)` for every message of `topics` with
    /// `first <= timestamp <= last`, in timestamp order.
    pub fn read<E: From<BagError>>(
        &self,
        topics: &HashSet<String>,
        first: u64,
        last: u64,
        mut f: impl FnMut(&Topic, u64, &[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let ids: Vec<String> = self
            .topics
            .values()
            .filter(|t| topics.contains(&t.name))
            .map(|t| t.id.to_string())
            .collect();
        if ids.is_empty() {
            return Ok(());
        }
        let conn = self.conn();
        // The ids are integers from the file itself, formatted here: no injection.
        let sql = format!(
            "SELECT topic_id, timestamp, data FROM messages \
             WHERE topic_id IN ({}) AND timestamp >= ?1 AND timestamp <= ?2 \
             ORDER BY timestamp, id",
            ids.join(",")
        );
        let mut st = conn.prepare(&sql).map_err(|e| self.err(e))?;
        let clamp = |t: u64| t.min(i64::MAX as u64) as i64;
        let mut rows = st
            .query([clamp(first), clamp(last)])
            .map_err(|e| self.err(e))?;
        while let Some(row) = rows.next().map_err(|e| self.err(e))? {
            let id: i64 = row.get(0).map_err(|e| self.err(e))?;
            let t: i64 = row.get(1).map_err(|e| self.err(e))?;
            let data = match row.get_ref(2).map_err(|e| self.err(e))? {
                ValueRef::Blob(b) => b,
                ValueRef::Null => &[][..],
                _ => {
                    return Err(BagError::Sqlite {
                        path: self.path.clone(),
                        message: format!("message at {t} of topic {id} is not a blob"),
                    }
                    .into())
                }
            };
            let Some(topic) = self.topics.get(&id) else {
                continue;
            };
            f(topic, t.max(0) as u64, data)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uris_escape_what_sqlite_would_parse() {
        assert_eq!(
            uri(Path::new("/a b/x?y#z%.db3")),
            "file:/a%20b/x%3Fy%23z%25.db3?mode=ro&immutable=1"
        );
    }
}
