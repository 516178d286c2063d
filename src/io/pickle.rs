//! A restricted unpickler: the part of Python's pickle format (protocols 2
//! to 5) that a checkpoint of nested dicts of NumPy arrays uses, and nothing
//! else. It never runs code: the only callables it knows are NumPy's array
//! and dtype constructors, which it interprets itself (`REDUCE` on anything
//! else is an error), so a hostile file can at worst be rejected.
//!
//! Mutable objects (dicts, lists, arrays being built) live in an arena and
//! the stack and memo hold indices into it, so an object that is memoised
//! and then filled (`EMPTY_DICT`, `BINPUT`, `MARK` … `SETITEMS`) is the same
//! object wherever it is referenced again, as in Python.

/// A decoded value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Key–value pairs in the order the pickle set them.
    Dict(Vec<(Value, Value)>),
    Array(Array),
}

/// A NumPy array: its dtype as NumPy spells it with the byte order
/// (`"<f4"`), shape, memory order and raw bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub fortran_order: bool,
    pub data: Vec<u8>,
}

impl Value {
    /// The value of `key` in a dict with string keys.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items.iter().find_map(|(k, v)| match k {
                Value::Str(s) if s == key => Some(v),
                _ => None,
            }),
            _ => None,
        }
    }
}

#[derive(Debug)]
enum Obj {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<usize>),
    List(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Global(String, String),
    /// A `numpy.dtype` with its type code (`"f4"`) and byte order
    /// (`'='` until its `BUILD` state says otherwise).
    Dtype(String, String),
    /// An `ndarray`, empty until its `BUILD`.
    Array(Option<Array>),
}

#[derive(Clone, Copy)]
enum Slot {
    Mark,
    Obj(usize),
}

/// Nesting deeper than this is not a checkpoint (and would recurse too far).
const MAX_DEPTH: usize = 64;

struct Machine<'a> {
    bytes: &'a [u8],
    pos: usize,
    objs: Vec<Obj>,
    stack: Vec<Slot>,
    memo: std::collections::HashMap<u64, usize>,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| format!("truncated at byte {} (needs {n} more)", self.pos))?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn uint(&mut self, n: usize) -> R<u64> {
        let s = self.take(n)?;
        Ok(s.iter().rev().fold(0u64, |acc, &b| (acc << 8) | b as u64))
    }

    fn len(&mut self, n: usize) -> R<usize> {
        let v = self.uint(n)?;
        usize::try_from(v).map_err(|_| format!("length {v} too large"))
    }

    fn line(&mut self) -> R<String> {
        let rest = &self.bytes[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("unterminated GLOBAL line")?;
        let s = std::str::from_utf8(&rest[..end]).map_err(|_| "GLOBAL name is not UTF-8")?;
        self.pos += end + 1;
        Ok(s.to_string())
    }

    fn push(&mut self, o: Obj) {
        self.objs.push(o);
        self.stack.push(Slot::Obj(self.objs.len() - 1));
    }

    fn pop(&mut self) -> R<usize> {
        match self.stack.pop() {
            Some(Slot::Obj(i)) => Ok(i),
            Some(Slot::Mark) => Err("unexpected MARK on the stack".into()),
            None => Err("stack underflow".into()),
        }
    }

    fn top(&self) -> R<usize> {
        match self.stack.last() {
            Some(Slot::Obj(i)) => Ok(*i),
            _ => Err("no object on the stack".into()),
        }
    }

    /// Everything above the topmost MARK, which is removed too.
    fn pop_to_mark(&mut self) -> R<Vec<usize>> {
        let at = self
            .stack
            .iter()
            .rposition(|s| matches!(s, Slot::Mark))
            .ok_or("no MARK on the stack")?;
        let items = self.stack[at + 1..]
            .iter()
            // No mark lies above the topmost one.
            .filter_map(|s| match s {
                Slot::Obj(i) => Some(*i),
                Slot::Mark => None,
            })
            .collect();
        self.stack.truncate(at);
        Ok(items)
    }

    fn memo_put(&mut self, key: u64) -> R<()> {
        let top = self.top()?;
        self.memo.insert(key, top);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> R<()> {
        let i = *self
            .memo
            .get(&key)
            .ok_or_else(|| format!("memo {key} read before it was written"))?;
        self.stack.push(Slot::Obj(i));
        Ok(())
    }

    fn set_items(&mut self, dict: usize, items: &[usize]) -> R<()> {
        if !items.len().is_multiple_of(2) {
            return Err("SETITEMS with an odd number of items".into());
        }
        match &mut self.objs[dict] {
            Obj::Dict(d) => {
                d.extend(items.chunks_exact(2).map(|kv| (kv[0], kv[1])));
                Ok(())
            }
            _ => Err("SETITEM(S) on something that is not a dict".into()),
        }
    }

    fn str_of(&self, i: usize) -> Option<&str> {
        match &self.objs[i] {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    fn tuple_of(&self, i: usize) -> R<&[usize]> {
        match &self.objs[i] {
            Obj::Tuple(t) => Ok(t),
            _ => Err("expected a tuple".into()),
        }
    }

    fn int_of(&self, i: usize) -> R<i64> {
        match self.objs[i] {
            Obj::Int(v) => Ok(v),
            _ => Err("expected an int".into()),
        }
    }

    /// `REDUCE`: only NumPy's array reconstructor and dtype constructor.
    fn reduce(&mut self) -> R<()> {
        let args = self.pop()?;
        let callable = self.pop()?;
        let Obj::Global(module, name) = &self.objs[callable] else {
            return Err("REDUCE of something that is not a global".into());
        };
        let numpy = matches!(
            module.as_str(),
            "numpy.core.multiarray" | "numpy._core.multiarray"
        );
        let obj = if numpy && name == "_reconstruct" {
            Obj::Array(None)
        } else if module == "numpy" && name == "dtype" {
            let args = self.tuple_of(args)?;
            let code = args
                .first()
                .and_then(|&a| self.str_of(a))
                .ok_or("numpy.dtype without a type code")?;
            Obj::Dtype(code.to_string(), "=".to_string())
        } else {
            return Err(format!(
                "calls {module}.{name}, which a checkpoint of arrays does not need"
            ));
        };
        self.push(obj);
        Ok(())
    }

    /// `BUILD`: the state of an array (version, shape, dtype, Fortran
    /// order, raw bytes) or of a dtype (version, byte order, …).
    fn build(&mut self) -> R<()> {
        let state = self.pop()?;
        let target = self.top()?;
        let st = self.tuple_of(state)?.to_vec();
        match &self.objs[target] {
            Obj::Dtype(..) => {
                let order = st
                    .get(1)
                    .and_then(|&o| self.str_of(o))
                    .ok_or("dtype state without a byte order")?
                    .to_string();
                if let Obj::Dtype(_, o) = &mut self.objs[target] {
                    *o = order;
                }
                Ok(())
            }
            Obj::Array(None) => {
                let [_, shape, dtype, fortran, data] = st[..] else {
                    return Err(format!("array state has {} fields, not 5", st.len()));
                };
                let shape = self
                    .tuple_of(shape)?
                    .iter()
                    .map(|&d| {
                        let v = self.int_of(d)?;
                        usize::try_from(v).map_err(|_| format!("array dimension {v}"))
                    })
                    .collect::<R<Vec<usize>>>()?;
                let Obj::Dtype(code, order) = &self.objs[dtype] else {
                    return Err("array state without a dtype".into());
                };
                let fortran_order = match self.objs[fortran] {
                    Obj::Bool(b) => b,
                    Obj::Int(v) => v != 0,
                    _ => return Err("array Fortran flag is not a bool".into()),
                };
                let Obj::Bytes(bytes) = &self.objs[data] else {
                    return Err("array data is not raw bytes (an object array?)".into());
                };
                let array = Array {
                    dtype: format!("{order}{code}"),
                    shape,
                    fortran_order,
                    data: bytes.clone(),
                };
                self.objs[target] = Obj::Array(Some(array));
                Ok(())
            }
            _ => Err("BUILD of something that is not a NumPy array or dtype".into()),
        }
    }

    fn run(&mut self) -> R<usize> {
        loop {
            let at = self.pos;
            let op = self.take(1)?[0];
            match op {
                0x80 => {
                    let proto = self.uint(1)?;
                    if !(2..=5).contains(&proto) {
                        return Err(format!("pickle protocol {proto} (2 to 5 are read)"));
                    }
                }
                0x95 => {
                    self.uint(8)?; // FRAME: a size hint only
                }
                b'.' => return self.pop(),
                b'}' => self.push(Obj::Dict(Vec::new())),
                b']' => self.push(Obj::List(Vec::new())),
                b')' => self.push(Obj::Tuple(Vec::new())),
                b'(' => self.stack.push(Slot::Mark),
                b'N' => self.push(Obj::None),
                0x88 => self.push(Obj::Bool(true)),
                0x89 => self.push(Obj::Bool(false)),
                b'K' => {
                    let v = self.uint(1)? as i64;
                    self.push(Obj::Int(v));
                }
                b'M' => {
                    let v = self.uint(2)? as i64;
                    self.push(Obj::Int(v));
                }
                b'J' => {
                    let v = self.uint(4)? as u32 as i32 as i64;
                    self.push(Obj::Int(v));
                }
                0x8a => {
                    // LONG1: little-endian two's complement, at most 8 bytes here.
                    let n = self.len(1)?;
                    if n > 8 {
                        return Err(format!("integer of {n} bytes"));
                    }
                    let raw = self.uint(n)?;
                    let v = if n == 0 {
                        0
                    } else {
                        let shift = 64 - 8 * n as u32;
                        ((raw << shift) as i64) >> shift
                    };
                    self.push(Obj::Int(v));
                }
                b'G' => {
                    let s = self.take(8)?;
                    let v = f64::from_be_bytes(s.try_into().expect("8 bytes"));
                    self.push(Obj::Float(v));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        0x8c => self.len(1)?,
                        b'X' => self.len(4)?,
                        _ => self.len(8)?,
                    };
                    let s = std::str::from_utf8(self.take(n)?)
                        .map_err(|_| format!("string at byte {at} is not UTF-8"))?
                        .to_string();
                    self.push(Obj::Str(s));
                }
                b'C' | b'B' | 0x8e => {
                    let n = match op {
                        b'C' => self.len(1)?,
                        b'B' => self.len(4)?,
                        _ => self.len(8)?,
                    };
                    let b = self.take(n)?.to_vec();
                    self.push(Obj::Bytes(b));
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Obj::Global(module, name));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (self.str_of(module), self.str_of(name)) else {
                        return Err("STACK_GLOBAL of non-strings".into());
                    };
                    let g = Obj::Global(m.to_string(), n.to_string());
                    self.push(g);
                }
                b't' => {
                    let items = self.pop_to_mark()?;
                    self.push(Obj::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = (0..n).map(|_| self.pop()).collect::<R<Vec<_>>>()?;
                    items.reverse();
                    self.push(Obj::Tuple(items));
                }
                b'q' => {
                    let k = self.uint(1)?;
                    self.memo_put(k)?;
                }
                b'r' => {
                    let k = self.uint(4)?;
                    self.memo_put(k)?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?;
                }
                b'h' => {
                    let k = self.uint(1)?;
                    self.memo_get(k)?;
                }
                b'j' => {
                    let k = self.uint(4)?;
                    self.memo_get(k)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let d = self.top()?;
                    self.set_items(d, &[k, v])?;
                }
                b'u' => {
                    let items = self.pop_to_mark()?;
                    let d = self.top()?;
                    self.set_items(d, &items)?;
                }
                b'a' | b'e' => {
                    let items = if op == b'a' {
                        vec![self.pop()?]
                    } else {
                        self.pop_to_mark()?
                    };
                    let l = self.top()?;
                    match &mut self.objs[l] {
                        Obj::List(list) => list.extend(items),
                        _ => return Err("APPEND(S) on something that is not a list".into()),
                    }
                }
                b'0' => {
                    self.stack.pop().ok_or("POP of an empty stack")?;
                }
                b'R' => self.reduce()?,
                b'b' => self.build()?,
                _ => {
                    return Err(format!(
                        "opcode 0x{op:02x} at byte {at} is not one a checkpoint of arrays uses"
                    ))
                }
            }
        }
    }

    fn value(&self, i: usize, depth: usize) -> R<Value> {
        if depth > MAX_DEPTH {
            return Err("nested too deeply".into());
        }
        let all = |v: &[usize]| -> R<Vec<Value>> {
            v.iter().map(|&j| self.value(j, depth + 1)).collect()
        };
        Ok(match &self.objs[i] {
            Obj::None => Value::None,
            Obj::Bool(b) => Value::Bool(*b),
            Obj::Int(v) => Value::Int(*v),
            Obj::Float(v) => Value::Float(*v),
            Obj::Str(s) => Value::Str(s.clone()),
            Obj::Bytes(b) => Value::Bytes(b.clone()),
            Obj::Tuple(t) => Value::Tuple(all(t)?),
            Obj::List(l) => Value::List(all(l)?),
            Obj::Dict(d) => Value::Dict(
                d.iter()
                    .map(|&(k, v)| Ok((self.value(k, depth + 1)?, self.value(v, depth + 1)?)))
                    .collect::<R<_>>()?,
            ),
            Obj::Array(Some(a)) => Value::Array(a.clone()),
            Obj::Array(None) => return Err("an ndarray without its state".into()),
            Obj::Global(m, n) => return Err(format!("a bare global {m}.{n} in the data")),
            Obj::Dtype(..) => return Err("a bare dtype in the data".into()),
        })
    }
}

/// Decode a pickle. The error says what was wrong and where.
pub fn parse(bytes: &[u8]) -> std::result::Result<Value, String> {
    let mut m = Machine {
        bytes,
        pos: 0,
        objs: Vec::new(),
        stack: Vec::new(),
        memo: Default::default(),
    };
    let root = m.run()?;
    m.value(root, 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What `pickle.dumps({'a': {'w': np.array([1.5, -2], '<f4')}, 'n': 7}, 3)`
    /// writes, assembled opcode by opcode (memo, a shared dtype by BINGET).
    fn sample() -> Vec<u8> {
        let mut p = vec![0x80, 3, b'}', b'q', 0, b'('];
        let s = |p: &mut Vec<u8>, t: &str| {
            p.push(b'X');
            p.extend((t.len() as u32).to_le_bytes());
            p.extend(t.as_bytes());
        };
        s(&mut p, "a");
        p.extend([b'}', b'q', 1]);
        s(&mut p, "w");
        p.extend(b"cnumpy.core.multiarray\n_reconstruct\nq\x02cnumpy\nndarray\nq\x03");
        p.extend([
            b'K', 0, 0x85, b'C', 1, b'b', 0x87, b'R', b'(', b'K', 1, b'K', 2, 0x85,
        ]);
        p.extend(b"cnumpy\ndtype\nq\x04");
        s(&mut p, "f4");
        p.extend([0x89, 0x88, 0x87, b'R', b'q', 5, b'(', b'K', 3]);
        s(&mut p, "<");
        p.extend([b'N', b'N', b'N', b'J']);
        p.extend((-1i32).to_le_bytes());
        p.extend([b'J']);
        p.extend((-1i32).to_le_bytes());
        p.extend([b'K', 0, b't', b'b', 0x89, b'B']);
        p.extend(8u32.to_le_bytes());
        p.extend(1.5f32.to_le_bytes());
        p.extend((-2f32).to_le_bytes());
        p.extend([b't', b'b', b's']);
        s(&mut p, "n");
        p.extend([b'K', 7, b'u', b'.']);
        p
    }

    #[test]
    fn reads_nested_dicts_of_arrays() {
        let v = parse(&sample()).unwrap();
        assert_eq!(v.get("n"), Some(&Value::Int(7)));
        let Some(Value::Array(a)) = v.get("a").and_then(|a| a.get("w")) else {
            panic!("no array in {v:?}");
        };
        assert_eq!(a.dtype, "<f4");
        assert_eq!(a.shape, vec![2]);
        assert!(!a.fortran_order);
        assert_eq!(&a.data[..4], &1.5f32.to_le_bytes());
    }

    #[test]
    fn rejects_truncation_and_foreign_callables() {
        let p = sample();
        for cut in [1, 10, p.len() / 2, p.len() - 1] {
            assert!(parse(&p[..cut]).is_err(), "cut at {cut}");
        }
        let evil = b"\x80\x03cos\nsystem\nX\x02\x00\x00\x00ls\x85R.";
        let e = parse(evil).unwrap_err();
        assert!(e.contains("os.system"), "{e}");
    }
}
