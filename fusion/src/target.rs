//! The LED target: 16 non-coplanar infrared LEDs on a 560 × 320 mm board (docs/design.md §1), their
//! positions in the world frame (from the target's CMM calibration placed by the laser
//! tracker), and the in-plane layout the correspondence search works with.

use nalgebra::{Matrix3, SymmetricEigen, Vector2, Vector3};

/// The most LEDs a target may have (agvloc's has 16; a 20 000-LED file once ran for 11 minutes
/// in the correspondence search).
pub const MAX_LEDS: usize = 64;

/// One LED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Led {
    /// Its id (as in `target.toml`).
    pub id: u32,
    /// Its centre, world frame, metres.
    pub position_m: Vector3<f64>,
}

/// A target is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TargetError {
    /// Fewer than 6 LEDs (a pose needs 6).
    #[error("{0} LEDs: a target needs at least 6")]
    TooFew(usize),
    /// More LEDs than any target has: the correspondence search grows with their number.
    #[error("{0} LEDs: a target has at most {max}", max = MAX_LEDS)]
    TooMany(usize),
    /// An LED further than a kilometre from the world origin: a unit error.
    #[error("LED {0} is more than 1 km from the origin: coordinates are in millimetres")]
    TooFar(u32),
    /// Two LEDs share an id.
    #[error("LED id {0} appears twice")]
    DuplicateId(u32),
    /// A coordinate is not a number.
    #[error("LED {0} has a coordinate that is not a number")]
    NotFinite(u32),
    /// The LEDs lie on a line (or a point): no pose can be found from them.
    #[error("the LEDs lie on a line: their spread is {0:.1} mm across")]
    Degenerate(f64),
}

/// A target.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Its name.
    pub name: String,
    /// Its LEDs.
    pub leds: Vec<Led>,
    /// In-plane coordinates of each LED (same order): `w` horizontal, `h` up (world z), m.
    pub layout: Vec<Vector2<f64>>,
    /// Each LED's offset along the normal, m (what makes the target non-coplanar).
    pub depth: Vec<f64>,
    /// The board's normal (unit, horizontal), world frame; its sign is a convention (x ≥ 0).
    pub normal: Vector3<f64>,
    /// The LEDs' centroid, world, m.
    pub centre_m: Vector3<f64>,
}

impl Target {
    /// A target from its LEDs; checks them.
    pub fn new(name: String, leds: Vec<Led>) -> Result<Self, TargetError> {
        if leds.len() < 6 {
            return Err(TargetError::TooFew(leds.len()));
        }
        if leds.len() > MAX_LEDS {
            return Err(TargetError::TooMany(leds.len()));
        }
        for (i, l) in leds.iter().enumerate() {
            if !l.position_m.iter().all(|v| v.is_finite()) {
                return Err(TargetError::NotFinite(l.id));
            }
            if l.position_m.norm() > 1000.0 {
                return Err(TargetError::TooFar(l.id));
            }
            if leds[..i].iter().any(|o| o.id == l.id) {
                return Err(TargetError::DuplicateId(l.id));
            }
        }
        let n = leds.len() as f64;
        let centre = leds.iter().map(|l| l.position_m).sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        for l in &leds {
            let d = l.position_m - centre;
            cov += d * d.transpose();
        }
        let eig = SymmetricEigen::new(cov / n);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let second = eig.eigenvalues[order[1]].max(0.0).sqrt();
        if second < 1e-3 {
            return Err(TargetError::Degenerate(second * 2e3));
        }
        // The board's normal: the least spread axis, made horizontal. Which side is the
        // front cannot be told from the LEDs alone: the sign is fixed (x ≥ 0, then y ≥ 0) and
        // the correspondence search tries the layout both ways round.
        let mut normal = eig.eigenvectors.column(order[2]).into_owned();
        normal[2] = 0.0;
        if normal.norm() < 1e-6 {
            normal = Vector3::x();
        }
        normal = normal.normalize();
        if normal[0] < -1e-12 || (normal[0].abs() <= 1e-12 && normal[1] < 0.0) {
            normal = -normal;
        }
        // Seen from the front (looking along −normal), image right is (−normal) × up.
        let right = (-normal).cross(&Vector3::z());
        let layout = leds
            .iter()
            .map(|l| {
                let d = l.position_m - centre;
                Vector2::new(d.dot(&right), d[2])
            })
            .collect();
        let depth = leds
            .iter()
            .map(|l| (l.position_m - centre).dot(&normal))
            .collect();
        Ok(Self {
            name,
            leds,
            layout,
            depth,
            normal,
            centre_m: centre,
        })
    }
}

impl Target {
    /// This target turned by `yaw_rad` about the vertical through the world origin, then moved by
    /// `offset_m` (a board drawn in its own frame placed in the hall; a rigid motion). Its name
    /// becomes `name`.
    pub fn placed(
        &self,
        name: &str,
        yaw_rad: f64,
        offset_m: Vector3<f64>,
    ) -> Result<Self, TargetError> {
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad);
        let leds = self
            .leds
            .iter()
            .map(|l| Led {
                id: l.id,
                position_m: r * l.position_m + offset_m,
            })
            .collect();
        Self::new(name.to_owned(), leds)
    }
}

impl Default for Target {
    /// The project's reference target `T1`, at the world origin facing +x: 4 columns 160 mm
    /// apart, 4 rows 80 mm apart, each column 12 mm higher than the one to its left (every LED
    /// has its own height, for the paper's sort-by-height), and depth offsets of 0–60 mm in an
    /// irregular pattern (non-coplanar, and no shifted subset looks the same).
    fn default() -> Self {
        const DEPTH_MM: [f64; 16] = [
            0.0, 40.0, 15.0, 55.0, 30.0, 5.0, 50.0, 20.0, 45.0, 10.0, 35.0, 60.0, 25.0, 0.0, 55.0,
            40.0,
        ];
        let leds = (0..16)
            .map(|k| {
                let (row, col) = (k / 4, k % 4);
                // Seen from +x (looking along −x), image right is +y.
                let y = -240.0 + 160.0 * col as f64;
                let z = 120.0 - 80.0 * row as f64 + 12.0 * col as f64;
                Led {
                    id: k as u32,
                    position_m: Vector3::new(DEPTH_MM[k] + 10.0, y, z) * 1e-3,
                }
            })
            .collect();
        Self::new("T1".to_string(), leds).unwrap_or_else(|_| unreachable!())
    }
}

/// The most targets a set may hold: the search when lost tries every one (≈ 9 ms each).
pub const MAX_TARGETS: usize = 32;

/// Two targets' LEDs must be at least this far apart (m): closer, they would be one board.
pub const MIN_TARGET_SEPARATION_M: f64 = 0.1;

/// A target set is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TargetSetError {
    /// No target.
    #[error("no target: a set needs at least one")]
    Empty,
    /// More targets than the search when lost can afford.
    #[error("{0} targets: a set has at most {max}", max = MAX_TARGETS)]
    TooMany(usize),
    /// Target id 0 means "no target" on the bus.
    #[error("target {0:?} has id 0: ids are 1 to 65535 (0 means no target on the bus)")]
    ZeroId(String),
    /// An id over 65535 (the PLC's register is 16 bits).
    #[error("target {name:?} has id {id}: ids are 1 to 65535")]
    IdTooLarge {
        /// Its name.
        name: String,
        /// Its id.
        id: u32,
    },
    /// Two targets share an id.
    #[error("target id {0} appears twice")]
    DuplicateId(u32),
    /// Two targets share a name.
    #[error("target name {0:?} appears twice")]
    DuplicateName(String),
    /// Two targets' LEDs are closer than [`MIN_TARGET_SEPARATION_M`]: the same board twice, or
    /// a placement error.
    #[error("targets {a} and {b} have LEDs {distance_mm:.0} mm apart: two targets' LEDs must be at least 100 mm apart (the same board entered twice?)")]
    Overlap {
        /// One target's id.
        a: u32,
        /// The other's.
        b: u32,
        /// Their closest LEDs' distance, mm.
        distance_mm: f64,
    },
    /// A facing given for an id the set does not have.
    #[error("no target with id {0} to give a facing")]
    NoSuchTarget(u32),
    /// A facing that is not a direction.
    #[error("target {id}: facing {facing_deg}° is not a direction")]
    BadFacing {
        /// The target's id.
        id: u32,
        /// What was given.
        facing_deg: f64,
    },
    /// A facing that is not the board's normal: its LEDs lie in a plane whose normal points
    /// elsewhere (a typo, or the board's normal given as its edge).
    #[error("target {id}: facing {facing_deg:.1}° is {off_deg:.1}° off the normal of its LEDs' plane ({normal_deg:.1}° or its opposite); at most 20° is taken")]
    FacingOffNormal {
        /// The target's id.
        id: u32,
        /// What was given, degrees.
        facing_deg: f64,
        /// The LEDs' plane normal, degrees (either way).
        normal_deg: f64,
        /// How far off, degrees.
        off_deg: f64,
    },
}

/// How far a target's given facing may be off its LEDs' plane normal, degrees.
pub const MAX_FACING_OFF_DEG: f64 = 20.0;

/// The targets placed in a hall, each with its id (docs/targets.md): the vision finds which one
/// it sees and never mixes the LEDs of two in one pose.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSet {
    ids: Vec<u32>,
    targets: Vec<Target>,
    /// The direction each target's normal points to in the world (towards where it can be
    /// seen from), rad, where the installation gave it: what the platform's hand-over needs.
    facings: Vec<Option<f64>>,
}

impl From<Target> for TargetSet {
    fn from(target: Target) -> Self {
        Self::single(target)
    }
}

impl TargetSet {
    /// A set from `(id, target)` pairs; checks them.
    pub fn new(entries: Vec<(u32, Target)>) -> Result<Self, TargetSetError> {
        if entries.is_empty() {
            return Err(TargetSetError::Empty);
        }
        if entries.len() > MAX_TARGETS {
            return Err(TargetSetError::TooMany(entries.len()));
        }
        for (k, (id, t)) in entries.iter().enumerate() {
            if *id == 0 {
                return Err(TargetSetError::ZeroId(t.name.clone()));
            }
            if *id > u32::from(u16::MAX) {
                return Err(TargetSetError::IdTooLarge {
                    name: t.name.clone(),
                    id: *id,
                });
            }
            for (oid, o) in &entries[..k] {
                if oid == id {
                    return Err(TargetSetError::DuplicateId(*id));
                }
                if o.name == t.name {
                    return Err(TargetSetError::DuplicateName(t.name.clone()));
                }
                let closest = t
                    .leds
                    .iter()
                    .flat_map(|a| {
                        o.leds
                            .iter()
                            .map(move |b| (a.position_m - b.position_m).norm())
                    })
                    .fold(f64::INFINITY, f64::min);
                if closest < MIN_TARGET_SEPARATION_M {
                    return Err(TargetSetError::Overlap {
                        a: *oid,
                        b: *id,
                        distance_mm: closest * 1e3,
                    });
                }
            }
        }
        let (ids, targets): (Vec<u32>, Vec<Target>) = entries.into_iter().unzip();
        let facings = vec![None; ids.len()];
        Ok(Self {
            ids,
            targets,
            facings,
        })
    }

    /// A set of one target, with id 1 (a `target.toml` on its own).
    pub fn single(target: Target) -> Self {
        Self {
            ids: vec![1],
            targets: vec![target],
            facings: vec![None],
        }
    }

    /// Gives target `id` the direction its normal points to in the world (`facing_rad`,
    /// counter-clockwise from +x): it must be within [`MAX_FACING_OFF_DEG`] of the normal of
    /// the plane its LEDs lie in (which says the axis, not which side the LEDs face).
    pub fn set_facing(&mut self, id: u32, facing_rad: f64) -> Result<(), TargetSetError> {
        let index = self.index_of(id).ok_or(TargetSetError::NoSuchTarget(id))?;
        if !facing_rad.is_finite() || facing_rad.abs() > 1e3 {
            return Err(TargetSetError::BadFacing {
                id,
                facing_deg: facing_rad.to_degrees(),
            });
        }
        let facing = crate::sr_cdkf::wrap(facing_rad);
        let n = self.targets[index].normal;
        let normal = n[1].atan2(n[0]);
        // The angle between the two lines (either direction of the normal).
        let off = crate::sr_cdkf::wrap(2.0 * (facing - normal)).abs() / 2.0;
        if off > MAX_FACING_OFF_DEG.to_radians() {
            return Err(TargetSetError::FacingOffNormal {
                id,
                facing_deg: facing.to_degrees(),
                normal_deg: normal.to_degrees(),
                off_deg: off.to_degrees(),
            });
        }
        self.facings[index] = Some(facing);
        Ok(())
    }

    /// The facing of the target at `index`, rad, if the installation gave it.
    pub fn facing(&self, index: usize) -> Option<f64> {
        self.facings.get(index).copied().flatten()
    }

    /// Every target as the platform's hand-over sees it (its id, the centre of its LEDs and its
    /// facing), or the id of the first target without a facing.
    pub fn placements(&self) -> Result<Vec<crate::handover::Placement>, u32> {
        self.iter()
            .enumerate()
            .map(|(k, (id, t))| {
                let facing = self.facing(k).ok_or(id)?;
                Ok(crate::handover::Placement {
                    id: u16::try_from(id).map_err(|_| id)?,
                    centre_m: t.centre_m.xy(),
                    normal_rad: facing,
                })
            })
            .collect()
    }

    /// Every target as the fusion's vibration at distance sees it: as
    /// [`TargetSet::placements`], a target without a facing facing along its LEDs' normal
    /// (a single `target.toml`), and an id beyond `u16` left out.
    pub fn sights(&self) -> Vec<crate::handover::Placement> {
        self.iter()
            .enumerate()
            .filter_map(|(k, (id, t))| {
                let facing = self.facing(k).unwrap_or(t.normal[1].atan2(t.normal[0]));
                Some(crate::handover::Placement {
                    id: u16::try_from(id).ok()?,
                    centre_m: t.centre_m.xy(),
                    normal_rad: facing,
                })
            })
            .collect()
    }

    /// How many targets.
    pub fn len(&self) -> usize {
        self.targets.len()
    }

    /// Never: a set has at least one target.
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// The target at `index`.
    pub fn get(&self, index: usize) -> Option<&Target> {
        self.targets.get(index)
    }

    /// The id of the target at `index` (0 if there is none).
    pub fn id(&self, index: usize) -> u32 {
        self.ids.get(index).copied().unwrap_or(0)
    }

    /// The index of the target with `id`.
    pub fn index_of(&self, id: u32) -> Option<usize> {
        self.ids.iter().position(|&i| i == id)
    }

    /// `(id, target)` in the set's order.
    pub fn iter(&self) -> impl Iterator<Item = (u32, &Target)> {
        self.ids.iter().copied().zip(&self.targets)
    }

    /// The targets, in the set's order.
    pub fn targets(&self) -> &[Target] {
        &self.targets
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_target_faces_plus_x_with_its_layout_upright() {
        let t = Target::default();
        assert_eq!(t.leds.len(), 16);
        assert!(t.normal.dot(&Vector3::x()) > 0.99, "{}", t.normal);
        // LED 0 (top left seen from the front) has the smallest w of the top row and the
        // largest h of its column.
        assert!(t.layout[0][0] < t.layout[1][0] && t.layout[0][1] > t.layout[4][1]);
        let mut h: Vec<f64> = t.layout.iter().map(|p| p[1]).collect();
        h.sort_by(f64::total_cmp);
        assert!(
            h.windows(2).all(|w| w[1] - w[0] > 0.011),
            "distinct heights"
        );
    }

    fn moved(t: &Target, name: &str, by: Vector3<f64>) -> Target {
        t.placed(name, 0.0, by).unwrap()
    }

    #[test]
    fn a_set_checks_its_ids_names_and_placements() {
        let t = Target::default();
        let far = moved(&t, "T2", Vector3::new(0.0, 3.0, 0.0));
        let set = TargetSet::new(vec![(7, t.clone()), (3, far.clone())]).unwrap();
        assert_eq!((set.len(), set.id(1), set.index_of(7)), (2, 3, Some(0)));
        assert_eq!(set.id(5), 0);
        assert_eq!(TargetSet::new(vec![]), Err(TargetSetError::Empty));
        assert_eq!(
            TargetSet::new(vec![(0, t.clone())]),
            Err(TargetSetError::ZeroId("T1".into()))
        );
        assert!(matches!(
            TargetSet::new(vec![(70_000, t.clone())]),
            Err(TargetSetError::IdTooLarge { id: 70_000, .. })
        ));
        assert_eq!(
            TargetSet::new(vec![(1, t.clone()), (1, far.clone())]),
            Err(TargetSetError::DuplicateId(1))
        );
        assert_eq!(
            TargetSet::new(vec![
                (1, t.clone()),
                (2, moved(&t, "T1", Vector3::y() * 3.0))
            ]),
            Err(TargetSetError::DuplicateName("T1".into()))
        );
        // The same board entered twice, 5 cm apart.
        let e = TargetSet::new(vec![
            (1, t.clone()),
            (2, moved(&t, "T9", Vector3::z() * 0.05)),
        ])
        .unwrap_err();
        assert!(
            matches!(e, TargetSetError::Overlap { a: 1, b: 2, distance_mm } if distance_mm <= 50.0 + 1e-6),
            "{e}"
        );
        assert_eq!(TargetSet::single(t).id(0), 1);
    }

    #[test]
    fn a_facing_must_be_the_boards_normal_and_every_target_needs_one_for_hand_over() {
        // The reference board faces +x; a copy 3 m away turned to face +y.
        let t = Target::default();
        let turned = t
            .placed(
                "T2",
                std::f64::consts::FRAC_PI_2,
                Vector3::new(0.0, 3.0, 0.0),
            )
            .unwrap();
        let mut set = TargetSet::new(vec![(1, t), (2, turned)]).unwrap();
        assert_eq!(set.placements(), Err(1), "no facing yet");
        set.set_facing(1, 0.0).unwrap();
        assert_eq!(set.placements(), Err(2));
        // Its LEDs' plane says the axis, not the side: +y and −y are both taken …
        set.set_facing(2, -std::f64::consts::FRAC_PI_2).unwrap();
        set.set_facing(2, std::f64::consts::FRAC_PI_2 + 0.2)
            .unwrap();
        // … but not 30° off it (the LEDs' plane is within a few degrees of the board's
        // normal: their depths differ), nor a facing that is no direction, nor an unknown id.
        let e = set
            .set_facing(2, std::f64::consts::FRAC_PI_2 + 0.55)
            .unwrap_err();
        assert!(
            matches!(e, TargetSetError::FacingOffNormal { id: 2, off_deg, .. } if off_deg > 25.0),
            "{e}"
        );
        assert!(matches!(
            set.set_facing(2, f64::NAN),
            Err(TargetSetError::BadFacing { id: 2, .. })
        ));
        assert_eq!(set.set_facing(9, 0.0), Err(TargetSetError::NoSuchTarget(9)));
        let p = set.placements().unwrap();
        assert_eq!((p[0].id, p[1].id), (1, 2));
        assert!((p[1].normal_rad - (std::f64::consts::FRAC_PI_2 + 0.2)).abs() < 1e-12);
        assert!((p[1].centre_m - set.get(1).unwrap().centre_m.xy()).norm() < 1e-12);
        assert_eq!(set.facing(0), Some(0.0));
    }

    #[test]
    fn bad_targets_are_refused() {
        let line: Vec<Led> = (0..8)
            .map(|k| Led {
                id: k,
                position_m: Vector3::new(0.0, k as f64 * 0.1, 0.0),
            })
            .collect();
        assert!(matches!(
            Target::new("L".into(), line),
            Err(TargetError::Degenerate(_))
        ));
        let few = Target::default().leds[..5].to_vec();
        assert_eq!(Target::new("F".into(), few), Err(TargetError::TooFew(5)));
    }
}
