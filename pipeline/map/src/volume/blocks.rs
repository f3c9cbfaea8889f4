//! The block arena: finding, allocating and evicting blocks, and the dirty chunks.

use super::{BLOCK, BlockKey, BlockMeta, CHUNK_BLOCKS, ChunkId, IntegrationStats, Volume, Voxel};

impl Volume {
    /// The voxel at integer voxel coordinates, if its block exists.
    pub fn voxel(&self, v: [i32; 3]) -> Option<&Voxel> {
        let b = v.map(|c| c.div_euclid(BLOCK));
        let slot = *self.index.get(&b)?;
        let l = v.map(|c| c.rem_euclid(BLOCK) as usize);
        Some(&self.blocks[slot as usize][(l[2] * BLOCK as usize + l[1]) * BLOCK as usize + l[0]])
    }

    /// Every chunk that holds at least one block.
    pub fn chunks(&self) -> Vec<ChunkId> {
        let mut set: Vec<ChunkId> = self.index.keys().map(|&b| ChunkId::of_block(b)).collect();
        set.sort_unstable();
        set.dedup();
        set
    }

    /// Takes the chunks that changed since the last call, sorted.
    pub fn take_dirty(&mut self, out: &mut Vec<ChunkId>) {
        out.clear();
        out.extend(self.dirty.drain());
        out.sort_unstable();
    }

    /// Marks a chunk for meshing again (its colours changed, for example).
    pub fn mark_dirty(&mut self, id: ChunkId) {
        self.dirty.insert(id);
    }

    pub(super) fn mark_block_dirty(&mut self, b: BlockKey) {
        let c = ChunkId::of_block(b);
        // A chunk is meshed from its voxels plus a one-voxel border, so a block on a face of
        // its chunk also changes the neighbour across that face (and across edges and corners).
        let side = |v: i32| match v.rem_euclid(CHUNK_BLOCKS) {
            0 => -1,
            r if r == CHUNK_BLOCKS - 1 => 1,
            _ => 0,
        };
        let off = b.map(side);
        let range = |o: i32| if o < 0 { -1..=0 } else { 0..=o };
        for dz in range(off[2]) {
            for dy in range(off[1]) {
                for dx in range(off[0]) {
                    self.dirty.insert(ChunkId([c.0[0] + dx, c.0[1] + dy, c.0[2] + dz]));
                }
            }
        }
    }

    /// Evicts the blocks seen longest ago, not counting those this integration touched.
    fn evict_some(&mut self) -> usize {
        self.sort_scratch.clear();
        for (i, m) in self.meta.iter().enumerate() {
            if m.used && m.last_seen != self.integration {
                self.sort_scratch.push((m.last_seen, i as u32));
            }
        }
        if self.sort_scratch.is_empty() {
            return 0;
        }
        self.sort_scratch.sort_unstable();
        let n = (self.p.max_blocks / 16).clamp(1, self.sort_scratch.len());
        for k in 0..n {
            let slot = self.sort_scratch[k].1 as usize;
            let key = self.meta[slot].key;
            self.index.remove(&key);
            self.meta[slot].used = false;
            self.free.push(slot as u32);
            self.mark_block_dirty(key);
        }
        self.evicted_total += n as u64;
        n
    }

    /// Allocates (or finds) the block, marking it touched by this integration.
    pub(super) fn touch(&mut self, b: BlockKey, stats: &mut IntegrationStats) {
        let slot = match self.index.get(&b) {
            Some(&s) => s,
            None => {
                if self.free.is_empty() {
                    stats.evicted += self.evict_some();
                }
                let Some(s) = self.free.pop() else {
                    stats.refused += 1;
                    self.refused_total += 1;
                    return;
                };
                self.blocks[s as usize].fill(Voxel::default());
                self.meta[s as usize] = BlockMeta { key: b, used: true, last_seen: 0 };
                self.index.insert(b, s);
                stats.allocated += 1;
                s
            }
        };
        let m = &mut self.meta[slot as usize];
        if m.last_seen != self.integration {
            m.last_seen = self.integration;
            self.touched.push(slot);
        }
    }
}
