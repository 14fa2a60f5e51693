//! The small expression language of family files (formats/family.md): shapes,
//! conditions, defaults and tiny sizes written as text, such as `3 * vh`,
//! `!contains(mlp_only, i) && (i + 1) % sparse_step == 0` or
//! `max(1, heads * full(kv_heads) / full(heads))`.
//!
//! Values are integers (`i64`), booleans and lists of integers. Operators, loosest
//! first: `||`; `&&`; `== != < <= > >=` (integers, or booleans for `==`/`!=`);
//! `+ -`; `* / %` (integer division rounds toward −∞, `%` takes the divisor's sign;
//! dividing by 0 is an error);
//! unary `! -`. Functions: `len(list)`, `contains(list, x)`, `min(a, b)`,
//! `max(a, b)`, `if(cond, a, b)`, and `full(name)` (a variable's value at full scale,
//! `crate::model::layout`). Overflow, a name that is not bound and a value of the
//! wrong type are errors naming the expression; nothing panics on a family file.

use std::collections::HashMap;

/// A value of the language.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Value {
    Int(i64),
    Bool(bool),
    List(Vec<i64>),
}

impl Value {
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Int(_) => "an integer",
            Value::Bool(_) => "a boolean",
            Value::List(_) => "a list",
        }
    }
}

/// Where names are looked up: the current values, and for `full(x)` the values at
/// full scale.
pub struct Scope<'a> {
    pub values: &'a HashMap<String, Value>,
    pub full: &'a HashMap<String, Value>,
}

/// A parsed expression.
#[derive(Clone, Debug, PartialEq)]
pub enum Expr {
    Int(i64),
    Bool(bool),
    Name(String),
    Not(Box<Expr>),
    Neg(Box<Expr>),
    Binary(Op, Box<Expr>, Box<Expr>),
    Call(String, Vec<Expr>),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Or,
    And,
    Eq,
    Ne,
    Lt,
    Le,
    Gt,
    Ge,
    Add,
    Sub,
    Mul,
    Div,
    Rem,
}

#[derive(Clone, Debug, PartialEq)]
enum Token {
    Int(i64),
    Ident(String),
    Sym(&'static str),
}

const SYMBOLS: &[&str] = &[
    "||", "&&", "==", "!=", "<=", ">=", "<", ">", "+", "-", "*", "/", "%", "!", "(", ")", ",",
];

fn tokens(text: &str) -> Result<Vec<Token>, String> {
    let mut out = Vec::new();
    let b = text.as_bytes();
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if c.is_ascii_whitespace() {
            i += 1;
        } else if c.is_ascii_digit() {
            let start = i;
            while i < b.len() && b[i].is_ascii_digit() {
                i += 1;
            }
            let v = text[start..i]
                .parse()
                .map_err(|_| format!("`{}` is not a 64-bit integer", &text[start..i]))?;
            out.push(Token::Int(v));
        } else if c.is_ascii_alphabetic() || c == b'_' {
            let start = i;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                i += 1;
            }
            out.push(Token::Ident(text[start..i].to_string()));
        } else if let Some(s) = SYMBOLS.iter().find(|s| text[i..].starts_with(**s)) {
            out.push(Token::Sym(s));
            i += s.len();
        } else {
            return Err(format!(
                "unexpected `{}`",
                &text[i..].chars().next().unwrap_or(' ')
            ));
        }
    }
    Ok(out)
}

struct Parser {
    toks: Vec<Token>,
    at: usize,
}

/// Binary operators by binding strength (loosest first).
const LEVELS: &[&[(&str, Op)]] = &[
    &[("||", Op::Or)],
    &[("&&", Op::And)],
    &[
        ("==", Op::Eq),
        ("!=", Op::Ne),
        ("<=", Op::Le),
        (">=", Op::Ge),
        ("<", Op::Lt),
        (">", Op::Gt),
    ],
    &[("+", Op::Add), ("-", Op::Sub)],
    &[("*", Op::Mul), ("/", Op::Div), ("%", Op::Rem)],
];

impl Parser {
    fn peek_sym(&self) -> Option<&'static str> {
        match self.toks.get(self.at) {
            Some(Token::Sym(s)) => Some(s),
            _ => None,
        }
    }

    fn expect(&mut self, sym: &str) -> Result<(), String> {
        if self.peek_sym() == Some(sym) {
            self.at += 1;
            Ok(())
        } else {
            Err(format!("expected `{sym}`"))
        }
    }

    fn level(&mut self, k: usize) -> Result<Expr, String> {
        if k == LEVELS.len() {
            return self.unary();
        }
        let mut left = self.level(k + 1)?;
        // Comparisons do not chain: `a < b < c` is an error, not a surprise.
        let chains = k != 2;
        loop {
            let Some(op) = self
                .peek_sym()
                .and_then(|s| LEVELS[k].iter().find(|(t, _)| *t == s).map(|(_, o)| *o))
            else {
                return Ok(left);
            };
            self.at += 1;
            let right = self.level(k + 1)?;
            left = Expr::Binary(op, Box::new(left), Box::new(right));
            if !chains {
                return Ok(left);
            }
        }
    }

    fn unary(&mut self) -> Result<Expr, String> {
        match self.peek_sym() {
            Some("!") => {
                self.at += 1;
                Ok(Expr::Not(Box::new(self.unary()?)))
            }
            Some("-") => {
                self.at += 1;
                Ok(Expr::Neg(Box::new(self.unary()?)))
            }
            _ => self.primary(),
        }
    }

    fn primary(&mut self) -> Result<Expr, String> {
        let tok = self.toks.get(self.at).cloned();
        self.at += 1;
        match tok {
            Some(Token::Int(v)) => Ok(Expr::Int(v)),
            Some(Token::Ident(n)) if n == "true" => Ok(Expr::Bool(true)),
            Some(Token::Ident(n)) if n == "false" => Ok(Expr::Bool(false)),
            Some(Token::Ident(n)) => {
                if self.peek_sym() != Some("(") {
                    return Ok(Expr::Name(n));
                }
                self.at += 1;
                let mut args = Vec::new();
                if self.peek_sym() != Some(")") {
                    loop {
                        args.push(self.level(0)?);
                        if self.peek_sym() == Some(",") {
                            self.at += 1;
                        } else {
                            break;
                        }
                    }
                }
                self.expect(")")?;
                Ok(Expr::Call(n, args))
            }
            Some(Token::Sym("(")) => {
                let e = self.level(0)?;
                self.expect(")")?;
                Ok(e)
            }
            Some(Token::Sym(s)) => Err(format!("unexpected `{s}`")),
            None => Err("unexpected end".into()),
        }
    }
}

impl Expr {
    /// Parses `text`; the message says what is wrong and where.
    pub fn parse(text: &str) -> Result<Expr, String> {
        let toks = tokens(text).map_err(|e| format!("`{text}`: {e}"))?;
        let mut p = Parser { toks, at: 0 };
        let e = p.level(0).map_err(|e| format!("`{text}`: {e}"))?;
        if p.at != p.toks.len() {
            return Err(format!("`{text}`: unexpected text after the expression"));
        }
        Ok(e)
    }

    /// The names the expression reads (`full(x)` included).
    pub fn names(&self, out: &mut Vec<String>) {
        match self {
            Expr::Int(_) | Expr::Bool(_) => {}
            Expr::Name(n) => out.push(n.clone()),
            Expr::Not(e) | Expr::Neg(e) => e.names(out),
            Expr::Binary(_, a, b) => {
                a.names(out);
                b.names(out);
            }
            Expr::Call(_, args) => args.iter().for_each(|a| a.names(out)),
        }
    }

    /// Evaluates the expression in `scope`.
    pub fn eval(&self, scope: &Scope) -> Result<Value, String> {
        let int = |e: &Expr| match e.eval(scope)? {
            Value::Int(v) => Ok(v),
            v => Err(format!("expected an integer, got {}", v.kind())),
        };
        let boolean = |e: &Expr| match e.eval(scope)? {
            Value::Bool(v) => Ok(v),
            v => Err(format!("expected a boolean, got {}", v.kind())),
        };
        let overflow = || "integer overflow".to_string();
        Ok(match self {
            Expr::Int(v) => Value::Int(*v),
            Expr::Bool(v) => Value::Bool(*v),
            Expr::Name(n) => scope
                .values
                .get(n)
                .cloned()
                .ok_or_else(|| format!("`{n}` is not defined"))?,
            Expr::Not(e) => Value::Bool(!boolean(e)?),
            Expr::Neg(e) => Value::Int(int(e)?.checked_neg().ok_or_else(overflow)?),
            Expr::Binary(op, a, b) => match op {
                Op::Or => Value::Bool(boolean(a)? || boolean(b)?),
                Op::And => Value::Bool(boolean(a)? && boolean(b)?),
                Op::Eq | Op::Ne => {
                    let (x, y) = (a.eval(scope)?, b.eval(scope)?);
                    if std::mem::discriminant(&x) != std::mem::discriminant(&y) {
                        return Err(format!("cannot compare {} with {}", x.kind(), y.kind()));
                    }
                    Value::Bool((x == y) == (*op == Op::Eq))
                }
                Op::Lt | Op::Le | Op::Gt | Op::Ge => {
                    let (x, y) = (int(a)?, int(b)?);
                    Value::Bool(match op {
                        Op::Lt => x < y,
                        Op::Le => x <= y,
                        Op::Gt => x > y,
                        _ => x >= y,
                    })
                }
                Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Rem => {
                    let (x, y) = (int(a)?, int(b)?);
                    if matches!(op, Op::Div | Op::Rem) && y == 0 {
                        return Err("division by zero".into());
                    }
                    Value::Int(
                        match op {
                            Op::Add => x.checked_add(y),
                            Op::Sub => x.checked_sub(y),
                            Op::Mul => x.checked_mul(y),
                            // Toward −∞: truncate, then step down when the signs differ.
                            Op::Div => x.checked_div(y).map(|q| {
                                if x % y != 0 && ((x < 0) != (y < 0)) {
                                    q - 1
                                } else {
                                    q
                                }
                            }),
                            // The remainder of that division (the sign of `y`).
                            _ => x.checked_rem(y).map(|r| {
                                if r != 0 && ((r < 0) != (y < 0)) {
                                    r + y
                                } else {
                                    r
                                }
                            }),
                        }
                        .ok_or_else(overflow)?,
                    )
                }
            },
            Expr::Call(f, args) => {
                let arity = |n: usize| {
                    if args.len() == n {
                        Ok(())
                    } else {
                        Err(format!("`{f}` takes {n} argument(s), not {}", args.len()))
                    }
                };
                let list = |e: &Expr| match e.eval(scope)? {
                    Value::List(v) => Ok(v),
                    v => Err(format!("`{f}` expects a list, got {}", v.kind())),
                };
                match f.as_str() {
                    "len" => {
                        arity(1)?;
                        Value::Int(list(&args[0])?.len() as i64)
                    }
                    "contains" => {
                        arity(2)?;
                        Value::Bool(list(&args[0])?.contains(&int(&args[1])?))
                    }
                    "min" | "max" => {
                        arity(2)?;
                        let (x, y) = (int(&args[0])?, int(&args[1])?);
                        Value::Int(if f == "min" { x.min(y) } else { x.max(y) })
                    }
                    "if" => {
                        arity(3)?;
                        if boolean(&args[0])? {
                            args[1].eval(scope)?
                        } else {
                            args[2].eval(scope)?
                        }
                    }
                    "full" => {
                        arity(1)?;
                        let Expr::Name(n) = &args[0] else {
                            return Err("`full` takes a variable name".into());
                        };
                        scope
                            .full
                            .get(n)
                            .cloned()
                            .ok_or_else(|| format!("`{n}` is not defined"))?
                    }
                    _ => return Err(format!("unknown function `{f}`")),
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eval(text: &str, vars: &[(&str, Value)]) -> Result<Value, String> {
        let values: HashMap<String, Value> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        let full: HashMap<String, Value> = [("h".to_string(), Value::Int(1000))].into();
        Expr::parse(text)?.eval(&Scope {
            values: &values,
            full: &full,
        })
    }

    #[test]
    fn arithmetic_and_precedence_by_hand() {
        let i = |v| Value::Int(v);
        // 2 + 3·4 = 14; (2 + 3)·4 = 20; 7 / 2 = 3; −7 / 2 = −4 (toward −∞); 7 % 3 = 1.
        assert_eq!(eval("2 + 3 * 4", &[]), Ok(i(14)));
        assert_eq!(eval("(2 + 3) * 4", &[]), Ok(i(20)));
        assert_eq!(eval("7 / 2", &[]), Ok(i(3)));
        assert_eq!(eval("-7 / 2", &[]), Ok(i(-4)));
        assert_eq!(eval("7 / -2", &[]), Ok(i(-4)));
        assert_eq!(eval("7 % 3", &[]), Ok(i(1)));
        assert_eq!(eval("10 - 4 - 3", &[]), Ok(i(3)));
        // vh·s² with vh = 32, s = 2: 128.
        assert_eq!(
            eval("vh * s * s", &[("vh", i(32)), ("s", i(2))]),
            Ok(i(128))
        );
        assert_eq!(
            eval("max(1, 4 * kv / heads)", &[("kv", i(8)), ("heads", i(32))]),
            Ok(i(1))
        );
        assert_eq!(eval("min(3, h) + full(h)", &[("h", i(64))]), Ok(i(1003)));
    }

    #[test]
    fn conditions_lists_and_if() {
        let l = Value::List(vec![0, 3]);
        let moe = "!contains(mlp_only, i) && (i + 1) % step == 0";
        let at = |i| {
            eval(
                moe,
                &[
                    ("mlp_only", l.clone()),
                    ("i", Value::Int(i)),
                    ("step", Value::Int(2)),
                ],
            )
        };
        // Layers 1 and 5 are sparse (i + 1 even, not listed); 3 is listed; 2 is odd+1.
        assert_eq!(at(1), Ok(Value::Bool(true)));
        assert_eq!(at(3), Ok(Value::Bool(false)));
        assert_eq!(at(2), Ok(Value::Bool(false)));
        assert_eq!(at(5), Ok(Value::Bool(true)));
        assert_eq!(eval("len(l)", &[("l", l.clone())]), Ok(Value::Int(2)));
        assert_eq!(
            eval("if(t, 1, 2)", &[("t", Value::Bool(false))]),
            Ok(Value::Int(2))
        );
        assert_eq!(
            eval("!t || 1 < 2", &[("t", Value::Bool(true))]),
            Ok(Value::Bool(true))
        );
    }

    #[test]
    fn errors_name_the_problem_and_never_panic() {
        for (text, want) in [
            ("1 / 0", "division by zero"),
            ("9223372036854775807 + 1", "overflow"),
            ("x + 1", "`x` is not defined"),
            ("1 +", "unexpected end"),
            ("1 < 2 < 3", "unexpected text"),
            ("true + 1", "expected an integer"),
            ("len(3)", "expects a list"),
            ("nope(1)", "unknown function"),
            ("1 == true", "cannot compare"),
            ("2 $ 3", "unexpected `$`"),
            ("99999999999999999999", "64-bit"),
        ] {
            let e = eval(text, &[]).unwrap_err();
            assert!(e.contains(want), "{text}: {e}");
        }
    }
}
