//! Observation schema: turns a decoded request into a validated [`Observation`].

use crate::msgpack::{NdArray, Value};

/// One camera image, HWC RGB uint8.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// The request key it came from (`observation/image`) or `view{i}` for starVLA lists.
    pub name: String,
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` bytes, row-major, RGB.
    pub rgb: Vec<u8>,
}

/// A validated observation, ready for a [`crate::PolicyBackend`].
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub images: Vec<Image>,
    /// Proprioceptive state; finite values only.
    pub state: Option<Vec<f32>>,
    pub prompt: String,
}

/// Which keys to read and what to expect (LIBERO defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationSchema {
    /// Required image keys, in the order they appear in [`Observation::images`].
    pub image_keys: Vec<String>,
    /// State key; `None` ignores the state.
    pub state_key: Option<String>,
    pub prompt_key: String,
    /// Expected `(height, width)`; `None` accepts any size.
    pub image_size: Option<(usize, usize)>,
    /// Expected number of state values; `None` accepts any.
    pub state_dim: Option<usize>,
    /// If true, a missing state is an error.
    pub require_state: bool,
}

impl Default for ObservationSchema {
    fn default() -> Self {
        ObservationSchema::libero()
    }
}

impl ObservationSchema {
    /// openpi's LIBERO example keys: two 224×224 RGB views, an 8-dim state and a prompt.
    pub fn libero() -> Self {
        ObservationSchema {
            image_keys: vec!["observation/image".into(), "observation/wrist_image".into()],
            state_key: Some("observation/state".into()),
            prompt_key: "prompt".into(),
            image_size: Some((224, 224)),
            state_dim: Some(8),
            require_state: true,
        }
    }

    /// Validates an openpi-style flat observation map. Extra keys are ignored as openpi does,
    /// except images: an HxWx3 uint8 array under a key the schema does not name is a camera the
    /// policy was not trained on, and an error that names it.
    pub fn parse_openpi(&self, obs: &Value) -> Result<Observation, String> {
        let Value::Map(entries) = obs else {
            return Err(format!("observation must be a map, got {}", obs.kind()));
        };
        if let Some((key, _)) = entries.iter().find(|(k, v)| {
            is_image(v)
                && k.key_str()
                    .is_some_and(|k| !self.image_keys.iter().any(|i| i == k))
        }) {
            return Err(format!(
                "unexpected image `{}`: the policy takes {} image(s): {}",
                key.key_str().unwrap_or("?"),
                self.image_keys.len(),
                self.image_keys.join(", ")
            ));
        }
        let mut images = Vec::with_capacity(self.image_keys.len());
        for key in &self.image_keys {
            let v = obs
                .get(key)
                .ok_or_else(|| format!("missing key `{key}` (HxWx3 uint8 image)"))?;
            images.push(self.image(key, v)?);
        }
        let state = match &self.state_key {
            Some(key) => match obs.get(key) {
                Some(v) => Some(self.state(key, v)?),
                None if self.require_state => {
                    return Err(format!(
                        "missing key `{key}` (state vector{})",
                        self.dim_hint()
                    ))
                }
                None => None,
            },
            None => None,
        };
        let prompt = self.prompt(&self.prompt_key, obs.get(&self.prompt_key))?;
        Ok(Observation {
            images,
            state,
            prompt,
        })
    }

    /// The inverse of [`Self::parse_openpi`]: the flat map a client sends, images under
    /// `image_keys` in order (as uint8 HxWx3 ndarrays), the state as a float32 vector.
    pub fn to_openpi(&self, obs: &Observation) -> Result<Value, String> {
        if obs.images.len() != self.image_keys.len() {
            return Err(format!(
                "observation has {} images, the schema expects {} ({})",
                obs.images.len(),
                self.image_keys.len(),
                self.image_keys.join(", ")
            ));
        }
        let mut entries = Vec::with_capacity(self.image_keys.len() + 2);
        for (key, img) in self.image_keys.iter().zip(&obs.images) {
            let a = NdArray::from_u8(vec![img.height, img.width, 3], img.rgb.clone())
                .map_err(|e| format!("`{key}`: {e}"))?;
            entries.push((key.clone(), Value::NdArray(a)));
        }
        match (&self.state_key, &obs.state) {
            (Some(key), Some(s)) => {
                let a = NdArray::from_f32(vec![s.len()], s).map_err(|e| format!("`{key}`: {e}"))?;
                entries.push((key.clone(), Value::NdArray(a)));
            }
            (Some(key), None) if self.require_state => {
                return Err(format!("the schema requires a state under `{key}`"))
            }
            _ => {}
        }
        entries.push((self.prompt_key.clone(), Value::Str(obs.prompt.clone())));
        Ok(Value::map(entries))
    }

    /// Validates one starVLA example `{image: [HWC uint8, …], lang: str, state?: …}`.
    /// `key` is the example's path for error messages.
    pub fn parse_starvla_example(&self, key: &str, ex: &Value) -> Result<Observation, String> {
        if !matches!(ex, Value::Map(_)) {
            return Err(format!("`{key}` must be a map, got {}", ex.kind()));
        }
        let views = match ex.get("image") {
            Some(Value::Array(a)) => a.iter().collect::<Vec<_>>(),
            Some(v @ Value::NdArray(_)) => vec![v],
            Some(v) => {
                return Err(format!(
                    "`{key}.image` must be a list of images, got {}",
                    v.kind()
                ))
            }
            None => {
                return Err(format!(
                    "missing key `{key}.image` (list of HxWx3 uint8 images)"
                ))
            }
        };
        if views.is_empty() {
            return Err(format!("`{key}.image` is an empty list"));
        }
        if views.len() != self.image_keys.len() {
            return Err(format!(
                "`{key}.image` has {} view(s); the policy takes {} ({}, in this order)",
                views.len(),
                self.image_keys.len(),
                self.image_keys.join(", ")
            ));
        }
        let mut images = Vec::with_capacity(views.len());
        for (i, v) in views.into_iter().enumerate() {
            let mut img = self.image(&format!("{key}.image[{i}]"), v)?;
            img.name = format!("view{i}");
            images.push(img);
        }
        let state = match ex.get("state") {
            None | Some(Value::Nil) => None,
            Some(v) => Some(self.state(&format!("{key}.state"), v)?),
        };
        let prompt = self.prompt(&format!("{key}.lang"), ex.get("lang"))?;
        Ok(Observation {
            images,
            state,
            prompt,
        })
    }

    fn dim_hint(&self) -> String {
        match self.state_dim {
            Some(d) => format!(" of {d} floats"),
            None => String::new(),
        }
    }

    fn image(&self, key: &str, v: &Value) -> Result<Image, String> {
        let a = match v {
            Value::NdArray(a) => a,
            other => {
                return Err(format!(
                    "`{key}` must be a uint8 HxWx3 ndarray, got {}",
                    other.kind()
                ))
            }
        };
        let rgb = a.as_u8().map_err(|e| format!("`{key}`: {e}"))?;
        let (h, w) = match a.shape() {
            [h, w, 3] => (*h, *w),
            s => return Err(format!("`{key}` must have shape (H, W, 3), got {s:?}")),
        };
        if h == 0 || w == 0 {
            return Err(format!("`{key}` is empty ({h}x{w})"));
        }
        if let Some((eh, ew)) = self.image_size {
            if (h, w) != (eh, ew) {
                return Err(format!("`{key}` is {h}x{w}, expected {eh}x{ew} (HxW)"));
            }
        }
        Ok(Image {
            name: key.to_owned(),
            height: h,
            width: w,
            rgb: rgb.to_vec(),
        })
    }

    fn state(&self, key: &str, v: &Value) -> Result<Vec<f32>, String> {
        let vals: Vec<f64> = match v {
            Value::NdArray(a) => numeric_array(key, a)?,
            Value::Array(items) => items
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64()
                        .ok_or_else(|| format!("`{key}[{i}]` must be a number, got {}", x.kind()))
                })
                .collect::<Result<_, _>>()?,
            other => {
                return Err(format!(
                    "`{key}` must be a float ndarray, got {}",
                    other.kind()
                ))
            }
        };
        if let Some(d) = self.state_dim {
            if vals.len() != d {
                return Err(format!("`{key}` has {} values, expected {d}", vals.len()));
            }
        }
        if let Some(i) = vals.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "`{key}[{i}]` is {} (state must be finite)",
                vals[i]
            ));
        }
        Ok(vals.into_iter().map(|x| x as f32).collect())
    }

    fn prompt(&self, key: &str, v: Option<&Value>) -> Result<String, String> {
        match v {
            Some(Value::Str(s)) => Ok(s.clone()),
            Some(Value::Bin(b)) => String::from_utf8(b.clone())
                .map_err(|_| format!("`{key}` is bytes that are not UTF-8")),
            Some(other) => Err(format!("`{key}` must be a str, got {}", other.kind())),
            None => Err(format!("missing key `{key}` (task instruction str)")),
        }
    }
}

/// An HxWx3 uint8 array: what a camera frame looks like on the wire.
fn is_image(v: &Value) -> bool {
    matches!(v, Value::NdArray(a) if a.shape().len() == 3 && a.shape()[2] == 3 && a.as_u8().is_ok())
}

fn numeric_array(key: &str, a: &NdArray) -> Result<Vec<f64>, String> {
    if a.shape().iter().filter(|&&d| d != 1).count() > 1 {
        return Err(format!(
            "`{key}` must be a vector, got shape {:?}",
            a.shape()
        ));
    }
    Ok(a.as_f64_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(h: usize, w: usize) -> Value {
        Value::NdArray(NdArray::from_u8(vec![h, w, 3], vec![1; h * w * 3]).unwrap())
    }

    fn obs(state: &[f32]) -> Value {
        Value::map([
            ("observation/image", img(224, 224)),
            ("observation/wrist_image", img(224, 224)),
            (
                "observation/state",
                Value::NdArray(NdArray::from_f32(vec![state.len()], state).unwrap()),
            ),
            ("prompt", Value::Str("do it".into())),
        ])
    }

    #[test]
    fn accepts_libero() {
        let o = ObservationSchema::libero()
            .parse_openpi(&obs(&[0.0; 8]))
            .unwrap();
        assert_eq!(o.images.len(), 2);
        assert_eq!(o.images[1].name, "observation/wrist_image");
        assert_eq!(o.state.unwrap().len(), 8);
        assert_eq!(o.prompt, "do it");
    }

    #[test]
    fn to_openpi_round_trips_through_the_wire() {
        let s = ObservationSchema {
            image_size: None,
            ..ObservationSchema::libero()
        };
        let image = |name: &str, fill: u8| Image {
            name: name.into(),
            height: 4,
            width: 5,
            rgb: (0..60).map(|i| fill.wrapping_add(i as u8)).collect(),
        };
        let obs = Observation {
            images: vec![
                image("observation/image", 0),
                image("observation/wrist_image", 100),
            ],
            state: Some(vec![0.5, -1.25, 3.0, 1e-7, f32::MAX, -0.0, 2.0, 7.0]),
            prompt: "stack the red block".into(),
        };
        let wire = crate::msgpack::encode(&s.to_openpi(&obs).unwrap());
        let back = s
            .parse_openpi(&crate::msgpack::decode(&wire).unwrap())
            .unwrap();
        assert_eq!(back, obs);
        let e = s
            .to_openpi(&Observation {
                images: vec![image("x", 0)],
                ..obs
            })
            .unwrap_err();
        assert!(e.contains("1 images") && e.contains("expects 2"), "{e}");
    }

    #[test]
    fn a_one_camera_schema_takes_one_image_and_names_an_extra_one() {
        let s = ObservationSchema {
            image_keys: vec!["observation/image".into()],
            ..ObservationSchema::libero()
        };
        // extra non-image keys are ignored, as openpi does
        let mut one = obs(&[0.0; 8]);
        if let Value::Map(m) = &mut one {
            m.remove(1);
            m.push((Value::Str("episode_id".into()), Value::UInt(3)));
        }
        let o = s.parse_openpi(&one).unwrap();
        assert_eq!(o.images.len(), 1);
        let e = s.parse_openpi(&obs(&[0.0; 8])).unwrap_err();
        assert!(
            e.contains("unexpected image `observation/wrist_image`")
                && e.contains("1 image(s): observation/image"),
            "{e}"
        );
    }

    #[test]
    fn errors_name_the_key() {
        let s = ObservationSchema::libero();
        let e = s.parse_openpi(&obs(&[0.0; 7])).unwrap_err();
        assert!(
            e.contains("observation/state") && e.contains("expected 8"),
            "{e}"
        );
        let mut bad = [0.0; 8];
        bad[3] = f32::NAN;
        let e = s.parse_openpi(&obs(&bad)).unwrap_err();
        assert!(e.contains("observation/state[3]"), "{e}");
        let mut v = obs(&[0.0; 8]);
        if let Value::Map(m) = &mut v {
            m[0].1 = img(100, 224);
        }
        let e = s.parse_openpi(&v).unwrap_err();
        assert!(
            e.contains("observation/image") && e.contains("100x224"),
            "{e}"
        );
        let e = s
            .parse_openpi(&Value::map([("prompt", Value::Str("x".into()))]))
            .unwrap_err();
        assert!(e.contains("missing key `observation/image`"), "{e}");
    }
}
